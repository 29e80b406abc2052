"""`guidedvla-workbench`: open a checkpoint and a dataset of episodes in the browser and look at what the object,
skill and depth heads of the action decoder do, ask "what if", and compare two checkpoints.

    guidedvla-workbench --ckpt model.safetensors --data DATASET [--compare other.safetensors]
                        [--tokenizer PATH] [--session DIR] [--host 127.0.0.1] [--port 8080]
                        [--allow-origin URL ...]
    guidedvla-workbench --demo            # the shipped demo checkpoints (demo:pi0 vs demo:guidedvla) and episodes

The app prints its URL and shows the first frame at once; per-episode analysis runs in the background (progress
in the page) and is cached in the session folder, so reopening an episode is instant. Only the app's own pages
(and those named by --allow-origin) may open its websocket: another web page open in the same browser cannot
drive it.
"""

from __future__ import annotations

import argparse
import dataclasses
import http
import ipaddress
import logging
import os
import socket
import sys
import threading
import time
import urllib.parse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from guidedvla import demo
from guidedvla.cli import (
    Parser,
    add_cameras_argument,
    add_device_arguments,
    add_tokenizer_argument,
    dataset_path,
    existing_path,
    open_data,
    output_folder,
    port_number,
    run,
)
from guidedvla.errors import UserError

if TYPE_CHECKING:
    import viser

DEFAULT_SESSION = "runs/workbench"  # runs/ holds analyses (gitignored)
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
log = logging.getLogger("workbench")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="guidedvla-workbench",
        description="Open a checkpoint and a dataset of episodes in the browser: replay with per-head attention "
        "overlays, 3D, skill probe, t-SNE, what-if edits, comparison of two checkpoints, sweeps, rerun export.",
        epilog="examples:\n  guidedvla-workbench --ckpt run/guidedvla.safetensors --data data/suite "
        "--compare run/pi0.safetensors\n  guidedvla-workbench --demo",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--ckpt",
        type=existing_path,
        help="checkpoint (.safetensors file, lerobot or official GuidedVLA folder, or demo:NAME)",
    )
    parser.add_argument(
        "--data",
        type=dataset_path,
        help="LeRobot dataset folder, v3.0 or v2.1 (e.g. what `guidedvla collect` writes, or a hub dataset)",
    )
    add_cameras_argument(parser)
    parser.add_argument("--compare", type=existing_path, help="a second checkpoint to show side by side")
    add_tokenizer_argument(parser)
    parser.add_argument(
        "--session",
        type=output_folder,
        help=f"session folder for caches and exports (default ./{DEFAULT_SESSION})",
    )
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)"
    )
    parser.add_argument("--port", type=port_number, default=8080, help="port to bind (0: any free one)")
    parser.add_argument(
        "--allow-origin",
        action="append",
        default=[],
        metavar="URL",
        help="another web page origin (scheme://host:port) allowed to open the app's websocket, e.g. a proxy "
        "in front of it; repeatable. By default only the app's own pages may",
    )
    parser.add_argument("--demo", action="store_true", help="open the shipped demo checkpoints and episodes")
    add_device_arguments(parser)
    parser.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="also analyse every episode in the background on this Ray cluster, one model per worker, into the "
        "session ('local': a local one; HOST:PORT: the session folder must be shared by every node)",
    )
    return parser


def resolve_inputs(args: argparse.Namespace) -> tuple[Path, Path, Path | None]:
    """(checkpoint, dataset, compare checkpoint): the arguments as parsed (their types resolved `demo:NAME` and
    checked the paths), or with --demo the shipped assets for the ones not given."""
    ckpt, data, compare = args.ckpt, args.data, args.compare
    if args.demo:
        ckpt = ckpt or demo.resolve("demo:guidedvla")
        compare = compare or demo.resolve("demo:pi0")
        data = data or demo.resolve("demo:data")
    if not ckpt:
        raise UserError("no checkpoint given: pass --ckpt PATH (a .safetensors file) or --demo")
    if not data:
        raise UserError("no dataset given: pass --data DIR (a LeRobot v3.0 or v2.1 dataset folder) or --demo")
    return Path(ckpt), Path(data), Path(compare) if compare else None


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return host == "localhost"


def warn_if_exposed(host: str) -> bool:
    """True (and a warning on stderr) when `host` lets other machines connect."""
    loopback = is_loopback(host)
    if not loopback:
        print(
            f"warning: the workbench is bound to {host} and reachable from other machines; anyone who can reach "
            "this port can drive the loaded models. Use --host 127.0.0.1 to keep it local.",
            file=sys.stderr,
        )
    return not loopback


def parse_origin(text: str) -> tuple[str, str, int] | None:
    """(scheme, host, port) of an origin such as `http://host:8080`, or None when `text` is not an http(s)
    origin (a path, query, user name or another scheme makes it none)."""
    try:
        parts = urllib.parse.urlsplit(text.strip())
        port = parts.port
    except ValueError:
        return None
    if (
        parts.scheme not in ("http", "https")
        or not parts.hostname
        or parts.path not in ("", "/")
        or parts.query
        or parts.fragment
        or parts.username is not None
    ):
        return None
    return parts.scheme, parts.hostname.lower(), port or {"http": 80, "https": 443}[parts.scheme]


@dataclasses.dataclass(frozen=True)
class OriginPolicy:
    """Which web pages may talk to the server: its own (http(s)://HOST:PORT, HOST the bound host, 127.0.0.1,
    localhost, this machine's name when bound beyond loopback, or the address the connection came in on) and
    the origins the user allowed with --allow-origin."""

    hosts: frozenset[str]
    allowed: frozenset[tuple[str, str, int]] = frozenset()

    @classmethod
    def for_host(cls, host: str, allow: Sequence[str] = ()) -> OriginPolicy:
        hosts = {host.strip("[]").lower(), *LOOPBACK_NAMES}
        if not is_loopback(host):
            hosts.add(socket.gethostname().lower())  # no DNS lookup: getfqdn can hang without a resolver
        allowed = set()
        for url in allow:
            origin = parse_origin(url)
            if origin is None:
                raise UserError(
                    f"--allow-origin {url!r} is not a web origin; give scheme, host and port, "
                    "e.g. --allow-origin http://lab-proxy.example:8443"
                )
            allowed.add(origin)
        return cls(frozenset(hosts), frozenset(allowed))

    def allows(self, origins: list[str], local: tuple) -> bool:
        """Whether a request with these Origin headers, arriving on the local (address, port), may proceed."""
        if not origins:
            # Browsers send Origin on every websocket handshake, so a page's script always has one; only
            # non-browser clients (python websockets, curl) omit it, and those can reach the port anyway.
            return True
        origin = parse_origin(origins[0]) if len(origins) == 1 else None
        if origin is None:  # "null" (sandboxed frames, file://), malformed, or several
            return False
        # a page at the very address:port this connection arrived on is one this server served
        arrival = str(local[0]).lower().removeprefix("::ffff:")  # an IPv4 peer on a dual-stack socket
        own = origin[1] in self.hosts or origin[1] == arrival
        return origin in self.allowed or (own and origin[2] == local[1])

    def checking(self, process_request: Callable | None) -> Callable:
        """A websockets `process_request` that refuses (HTTP 403) requests from other origins, then defers to
        `process_request` (viser's static file server) for the rest."""

        def check(connection, request):
            origins = request.headers.get_all("Origin")
            if not self.allows(origins, connection.local_address):
                log.warning(
                    "refused a connection from the web page at %s: only the workbench's own pages may drive "
                    "it (start it with --allow-origin URL to allow another)",
                    ", ".join(origins),
                )
                return connection.respond(
                    http.HTTPStatus.FORBIDDEN, "this workbench accepts connections only from its own pages\n"
                )
            return None if process_request is None else process_request(connection, request)

        return check


_SERVE_LOCK = threading.Lock()


def start_server(
    host: str, port: int, policy: OriginPolicy | None = None, **viser_kwargs
) -> viser.ViserServer:
    """A started `viser.ViserServer` on host:port (the next free port above it if taken) that refuses websocket
    and HTTP requests coming from web pages `policy` does not allow (default: all but the app's own): viser
    1.1.1 checks no Origin, so any page the user visits could otherwise open ws://127.0.0.1:PORT through the
    user's browser and drive the workbench."""
    import viser
    import websockets.asyncio.server as ws_server

    policy = policy or OriginPolicy.for_host(host)
    original = ws_server.serve
    installed: list[bool] = []

    class serve_checking_origin(original):  # noqa: N801 (it stands in for `serve`)
        def __init__(self, handler, *args, process_request=None, **kwargs):
            super().__init__(handler, *args, process_request=policy.checking(process_request), **kwargs)
            installed.append(True)

    # viser builds its `websockets.asyncio.server.serve(...)` call inside WebsockServer's server-thread closure
    # and passes no `origins` or hook of its own, so the one seam is the name it calls, looked up on the
    # websockets module when that thread starts. ViserServer() returns only after the thread has bound the port,
    # so the stand-in is in place exactly for this construction (the lock covers servers built side by side).
    with _SERVE_LOCK:
        ws_server.serve = serve_checking_origin
        try:
            server = viser.ViserServer(host=host, port=port, **viser_kwargs)
        finally:
            ws_server.serve = original
    if not installed:  # fail closed if a viser upgrade starts its websocket some other way
        server.stop()
        raise RuntimeError(
            "viser started its websocket without websockets.asyncio.server.serve: no origin check"
        )
    return server


def launch(args: argparse.Namespace):
    """Load everything and start serving; returns the `Workbench` (the server runs on its own threads)."""
    from sessions import Session
    from workbench.analysis import load_model
    from workbench.source import DatasetSource
    from workbench.state import Workbench

    policy = OriginPolicy.for_host(args.host, args.allow_origin)
    if args.ray is not None:  # a bad address is said before anything loads
        from probes.cluster import check_address

        check_address(args.ray)
    ckpt, data, compare = resolve_inputs(args)
    source = DatasetSource(open_data(str(data), args.cameras))
    placement = {"tokenizer": args.tokenizer, "device": args.device, "dtype": args.dtype}
    models = [load_model(ckpt, source, **placement)]
    if compare is not None:
        models.append(load_model(compare, source, **placement))
        if models[1].name == models[0].name:
            models[1].name += " (compare)"
    session = Session.open(args.session or DEFAULT_SESSION, create=True)
    warn_if_exposed(args.host)
    server = start_server(args.host, args.port, policy, label="GuidedVLA Workbench", verbose=False)
    server.gui.configure_theme(control_width="large", show_share_button=False, show_logo=False)
    wb = Workbench(server, source, models, session)
    host = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
    wb.url = f"http://{host}:{server.get_port()}/"
    if args.ray is not None:
        from workbench.cluster_job import analyse_on_cluster

        analyse_on_cluster(wb, args.ray, tokenizer=args.tokenizer, device=args.device)
    return wb


def main(argv: list[str] | None = None) -> int:
    """Parse, open the inputs and serve until interrupted; bad input is one line on stderr (exit 2)."""
    started = time.perf_counter()
    opened: list = []

    def start(_) -> int:
        args = build_parser().parse_args(argv)
        logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
        os.environ.setdefault("MUJOCO_GL", "egl")
        opened.append(launch(args))
        return 0

    code = run(start, None)
    if code:
        return code
    wb = opened[0]
    print(f"GuidedVLA Workbench: {wb.url}  (ready in {time.perf_counter() - started:.1f} s)", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        wb.close()
        wb.server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
