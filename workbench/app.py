"""`guidedvla-workbench`: open a checkpoint and a dataset of episodes in the browser and look at what the object,
skill and depth heads of the action decoder do, ask "what if", and compare two checkpoints.

    guidedvla-workbench --ckpt model.safetensors --data DATASET [--compare other.safetensors]
                        [--session DIR] [--host 127.0.0.1] [--port 8080]
    guidedvla-workbench --demo            # the shipped demo checkpoints (demo:pi0 vs demo:guidedvla) and episodes

The app prints its URL and shows the first frame at once; per-episode analysis runs in the background (progress
in the page) and is cached in the session folder, so reopening an episode is instant.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import os
import sys
import time
from pathlib import Path

from guidedvla.errors import UserError

DEFAULT_SESSION = "runs/workbench"  # runs/ holds analyses (gitignored)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="guidedvla-workbench",
        description="Open a checkpoint and a dataset of episodes in the browser: replay with per-head attention "
        "overlays, 3D, skill probe, t-SNE, what-if edits, comparison of two checkpoints, sweeps, rerun export.",
        epilog="examples:\n  guidedvla-workbench --ckpt run/guidedvla.safetensors --data data/suite "
        "--compare run/pi0.safetensors\n  guidedvla-workbench --demo",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--ckpt", help="checkpoint (.safetensors file, lerobot folder, or demo:NAME)")
    parser.add_argument("--data", help="LeRobot v3 dataset folder (what `guidedvla collect` writes)")
    parser.add_argument("--compare", help="a second checkpoint to show side by side")
    parser.add_argument(
        "--session", help=f"session folder for caches and exports (default ./{DEFAULT_SESSION})"
    )
    parser.add_argument(
        "--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)"
    )
    parser.add_argument("--port", type=int, default=8080)
    parser.add_argument("--demo", action="store_true", help="open the shipped demo checkpoints and episodes")
    return parser


def _resolve_demo(name: str) -> Path:
    try:
        from guidedvla import demo
    except ImportError:
        raise UserError(
            f"{name} needs the demo assets (guidedvla.demo), which this installation lacks; "
            "pass --ckpt PATH --data DIR instead"
        ) from None
    return Path(demo.resolve(name))


def resolve_inputs(args: argparse.Namespace) -> tuple[Path, Path, Path | None]:
    """(checkpoint, dataset, compare checkpoint) from the arguments, demo names resolved, existence checked."""
    ckpt, data, compare = args.ckpt, args.data, args.compare
    if args.demo:
        ckpt = ckpt or "demo:guidedvla"
        compare = compare or "demo:pi0"
        data = data or "demo:data"
    if not ckpt:
        raise UserError("no checkpoint given: pass --ckpt PATH (a .safetensors file) or --demo")
    if not data:
        raise UserError("no dataset given: pass --data DIR (a LeRobot v3 dataset folder) or --demo")

    def path(value: str, what: str) -> Path:
        p = _resolve_demo(value) if value.startswith("demo:") else Path(value).expanduser()
        if not p.exists():
            raise UserError(f"{what} {p} does not exist; check the path")
        return p

    return (
        path(ckpt, "checkpoint"),
        path(data, "dataset"),
        path(compare, "checkpoint") if compare else None,
    )


def warn_if_exposed(host: str) -> bool:
    """True (and a warning on stderr) when `host` lets other machines connect."""
    try:
        loopback = ipaddress.ip_address(host).is_loopback
    except ValueError:
        loopback = host == "localhost"
    if not loopback:
        print(
            f"warning: the workbench is bound to {host} and reachable from other machines; anyone who can reach "
            "this port can drive the loaded models. Use --host 127.0.0.1 to keep it local.",
            file=sys.stderr,
        )
    return not loopback


def launch(args: argparse.Namespace):
    """Load everything and start serving; returns the `Workbench` (the server runs on its own threads)."""
    import viser

    from sessions import Session
    from workbench.analysis import load_model
    from workbench.source import DatasetSource
    from workbench.state import Workbench

    ckpt, data, compare = resolve_inputs(args)
    source = DatasetSource(data)
    models = [load_model(ckpt, source)]
    if compare is not None:
        models.append(load_model(compare, source))
        if models[1].name == models[0].name:
            models[1].name += " (compare)"
    session = Session.open(args.session or DEFAULT_SESSION, create=True)
    warn_if_exposed(args.host)
    server = viser.ViserServer(host=args.host, port=args.port, label="GuidedVLA Workbench", verbose=False)
    server.gui.configure_theme(control_width="large", show_share_button=False, show_logo=False)
    wb = Workbench(server, source, models, session)
    host = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
    wb.url = f"http://{host}:{server.get_port()}/"
    return wb


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s")
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        started = time.perf_counter()
        wb = launch(args)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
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
