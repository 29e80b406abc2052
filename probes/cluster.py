"""The one way this project reaches a Ray cluster: `connect(address)` for `--ray ADDRESS` (the sweeps' cells, the
distributed extraction of the report and the workbench's background analysis).

ADDRESS is "local" (a local 2-CPU cluster, started here and shut down after), "auto" (the cluster `ray start`
runs on this machine), HOST:PORT of a head node's GCS (`ray start --head` prints it) or ray://HOST:PORT (Ray
Client). A cluster this process joined before (`ray.init` already called) is used as it is. Ray itself retries
an unreachable GCS without end, so a HOST:PORT is first tried with a plain TCP connection: a bad address is one
sentence, in seconds.
"""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator
from types import ModuleType

from guidedvla.errors import UserError

PROBE_TIMEOUT_S = 5.0  # how long a HOST:PORT may take to accept a TCP connection
LOCAL_CPUS = 2  # the local cluster's CPUs ("local")


def _ray() -> ModuleType:
    try:
        import ray
    except ImportError:
        raise UserError("--ray needs the ray package; pip install 'guidedvla-workbench[dev]'") from None
    return ray


def check_address(address: str) -> None:
    """UserError unless `address` is "local", "auto" or a HOST:PORT (optionally ray://) that accepts a TCP
    connection within PROBE_TIMEOUT_S (and ray is installed)."""
    _ray()
    if address in ("local", "auto"):
        return
    host, colon, port = address.removeprefix("ray://").rpartition(":")
    if not colon or not host or not port.isdigit():
        raise UserError(
            f"--ray {address!r} is not a Ray address; pass HOST:PORT of the head node (`ray start --head` "
            "prints it), ray://HOST:PORT, auto (the cluster on this machine) or local"
        )
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=PROBE_TIMEOUT_S).close()
    except OSError as err:
        raise UserError(
            f"--ray {address}: no Ray cluster answers there ({err.strerror or err}); start one with "
            "`ray start --head` and pass the address it prints, or pass --ray local"
        ) from None


@contextlib.contextmanager
def connect(address: str) -> Iterator[ModuleType]:
    """The `ray` module connected to the cluster at `address` (module docstring); a connection made here is
    shut down when the block exits."""
    check_address(address)
    ray = _ray()
    started = not ray.is_initialized()
    if started:
        try:
            if address == "local":
                ray.init(num_cpus=LOCAL_CPUS, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=address, log_to_driver=False)
        except ConnectionError as err:  # "auto" without a cluster on this machine, or a GCS that went away
            found = "no Ray cluster runs on this machine" if address == "auto" else str(err).rstrip(".")
            raise UserError(
                f"--ray {address}: {found}; start one with `ray start --head` or pass --ray local"
            ) from None
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def user_error(err: BaseException) -> UserError | None:
    """The UserError a Ray task or actor raised, out of the RayTaskError that carries it (None if another)."""
    cause = getattr(err, "cause", None)
    return cause if isinstance(cause, UserError) else None
