"""Extraction over a Ray cluster (`--ray ADDRESS`, `probes.cluster.connect`): the episodes a session lacks are
sent to Ray actors, one per worker slot (a GPU, or `threads` CPUs of a node), each loading the checkpoint once
(`probes.extract.load_model`) and opening the dataset once with the driver's camera mapping; each actor stores
its records in the driver's session (the session folder must be on a file system every node sees, at the same
path), and the driver reads them back from there as from any earlier run (`extract_episode`, `cached_episode`).

An actor computes an episode exactly as `extract_episode` does in this process, so a record made on a worker
with this process's placement and torch threads is bit for bit the local one. Before it computes, an actor checks
that its record would be stored under the key the driver will read (same checkpoint bytes, tokenizer, dataset,
camera mapping, processor, spec and dtype), so a node that sees other files says so instead of filling the cache
with records nobody reads.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import socket
from collections.abc import Callable, Mapping, Sequence

import torch
from tqdm import tqdm

from guidedvla.data.batches import FrameDataset
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from probes import extract
from probes.cluster import connect, user_error
from probes.extract import ExtractSpec
from sessions import Session

# on_progress(done, total, detail) after each episode lands (and once at 0); raising in it stops the run: no
# further episode is sent and the ones under way are dropped (nothing partial is stored)
OnProgress = Callable[[int, int, str], None]


@dataclasses.dataclass(frozen=True)
class WorkerSetup:
    """What an actor rebuilds the driver's model and frames from (plain values: it travels to other nodes)."""

    session: str
    checkpoint: str
    tokenizer: str | None
    device: str
    dtype: str
    data: str
    cameras: str | Mapping[str, str] | None
    spec: ExtractSpec
    threads: int


class Extractor:
    """A Ray actor's state: one model and one dataset for its lifetime; it extracts episodes into the session."""

    def start(self, setup: WorkerSetup) -> None:
        """Load the model and open the dataset (a method, not __init__, so a UserError here reaches the driver)."""
        from guidedvla.data.open import open_dataset

        torch.set_num_threads(setup.threads)
        try:
            self.session = Session.open(setup.session)  # no create: a node that cannot see the folder says so
        except UserError:
            raise UserError(
                f"Ray node {socket.gethostname()} does not see the session folder {setup.session}; put it on a "
                "file system every node shares, at the same path"
            ) from None
        self.model = extract.load_model(
            self.session, setup.checkpoint, setup.tokenizer, setup.device, setup.dtype
        )
        self.frames = extract.open_frames(open_dataset(setup.data, setup.cameras, 1), self.model)
        self.spec = setup.spec

    def extract(self, episode: int, key: str) -> int:
        """Extract `episode` into the session (key: the entry the driver reads); returns its frame count."""
        entry = extract._cache(self.model, self.frames, episode, self.session, self.spec)
        if entry.key != key:
            raise UserError(
                f"a Ray worker would store episode {episode} under another cache key than the driver reads "
                f"({entry.key[:12]} vs {key[:12]}): its checkpoint, tokenizer or dataset files differ from the "
                "driver's; give every node the same files at the same paths"
            )
        record = extract.extract_episode(self.model, self.frames, episode, self.session, self.spec)
        return record.num_frames


def pending_episodes(
    model: Pi0Model, frames: FrameDataset, session: Session, spec: ExtractSpec, episodes: Sequence[int]
) -> dict[int, str]:
    """{episode: cache key} of the `episodes` the session holds no record of under `spec` (a record of every
    layer serves a spec of some, as in `extract.cached_episode`); only file headers are read."""
    out = {}
    for e in episodes:
        extract._check_episode(frames, e)
        entries = [
            extract._cache(model, frames, e, session, s)
            for s in (spec, dataclasses.replace(spec, layers=None))
        ]
        if not any(entry.exists() for entry in entries):
            out[int(e)] = entries[0].key
    return out


def _slots(ray, threads: int, gpu: bool) -> int:
    """How many actors the cluster holds at once: its GPUs, or the `threads`-CPU slots of its live nodes."""
    if gpu:
        return int(ray.cluster_resources().get("GPU", 0))
    return sum(int(n["Resources"].get("CPU", 0) // threads) for n in ray.nodes() if n.get("Alive"))


def extract_on_ray(
    address: str,
    model: Pi0Model,
    frames: FrameDataset,
    session: Session,
    spec: ExtractSpec | None = None,
    *,
    episodes: Sequence[int] | None = None,
    tokenizer: str | None = None,
    device: str | None = "auto",
    threads: int = 1,
    workers: int | None = None,
    on_progress: OnProgress | None = None,
) -> list[int]:
    """Store in `session` the records of the `episodes` (default all) it lacks under `spec`, computed on the Ray
    cluster at `address`; returns those episodes (none sent, and no connection made, when all are cached).

    `model` is the driver's, loaded by `extract.load_model` (its file, `tokenizer` and dtype are what the actors
    load); `frames` its `open_frames` (their dataset root and camera mapping are what the actors open). device:
    "auto" runs each actor on a GPU of its own where the cluster has GPUs, else on `threads` CPUs (torch threads);
    "cpu" or "cuda" forces one. (The command lines resolve `--device auto` on the driver, to cpu where it has no
    GPU, and refuse `--device cuda` there: a CPU-only driver cannot yet put actors on a cluster's GPUs.)
    workers: at most this many actors (default: as many as the cluster holds)."""
    spec = spec or ExtractSpec()
    episodes = list(frames.episodes if episodes is None else episodes)
    checkpoint = extract._PATHS.get(model)
    if checkpoint is None:
        raise ValueError(
            "extract_on_ray needs a model loaded by probes.extract.load_model: actors load its file"
        )
    pending = pending_episodes(model, frames, session, spec, episodes)
    if not pending:
        return []
    dtype = "bfloat16" if model.compute_dtype == torch.bfloat16 else "float32"
    with connect(address) as ray:
        has_gpus = ray.cluster_resources().get("GPU", 0) > 0
        gpu = str(device).startswith("cuda") or (device in (None, "auto") and has_gpus)
        if gpu and not has_gpus:
            raise UserError(
                f"--device {device}: the Ray cluster at {address} has no GPU; pass --device cpu or auto"
            )
        slots = _slots(ray, threads, gpu)
        if slots < 1:
            raise UserError(
                f"no node of the Ray cluster at {address} has {threads} CPUs; pass fewer --threads"
            )
        setup = WorkerSetup(
            session=str(session.root),
            checkpoint=str(checkpoint),
            tokenizer=None if tokenizer is None else str(tokenizer),
            device="cuda" if gpu else "cpu",  # a GPU actor sees its own GPU as cuda:0
            dtype=dtype,
            data=str(frames.source.root),
            cameras=frames.source.cameras_arg,
            spec=spec,
            threads=threads,
        )
        actor = ray.remote(Extractor).options(num_cpus=threads, num_gpus=1 if gpu else 0)
        actors = [actor.remote() for _ in range(min(len(pending), slots, workers or slots))]
        try:
            _get(ray, [a.start.remote(setup) for a in actors])
            return _dispatch(ray, actors, pending, on_progress)
        finally:
            for a in actors:
                ray.kill(a)


def fill_session(
    address: str,
    checkpoints: Sequence[str],
    data,
    session: Session,
    spec: ExtractSpec,
    *,
    episodes: Sequence[int] | None = None,
    tokenizer: str | None = None,
    device: str | None = "auto",
    dtype: str | None = None,
    threads: int = 1,
    progress: bool = True,
) -> tuple[list[Pi0Model], int]:
    """`extract_on_ray` for each checkpoint over the dataset `data` (a root or an opened `Dataset`), with a
    progress bar; returns the driver's models (hold them: `load_model` then hands the same objects to what
    reads the records next) and how many episodes the cluster computed."""
    models = [extract.load_model(session, c, tokenizer, device, dtype) for c in checkpoints]
    inputs = [(model, extract.open_frames(data, model), spec) for model in models]
    computed = 0
    with connect_if_pending(address, inputs, session, episodes):
        for model, frames, _ in inputs:
            with tqdm(desc=f"ray {address}", unit="episode", disable=not progress) as bar:

                def show(done: int, total: int, detail: str) -> None:
                    bar.total, bar.n = total, done
                    bar.set_postfix_str(detail)

                computed += len(
                    extract_on_ray(
                        address,
                        model,
                        frames,
                        session,
                        spec,
                        episodes=episodes,
                        tokenizer=tokenizer,
                        device=device,
                        threads=threads,
                        on_progress=show,
                    )
                )
    return models, computed


def connect_if_pending(
    address: str,
    inputs: Sequence[tuple[Pi0Model, FrameDataset, ExtractSpec]],
    session: Session,
    episodes: Sequence[int] | None = None,
) -> contextlib.AbstractContextManager:
    """One connection to the cluster for the `extract_on_ray` calls of several (model, frames, spec), made only
    if the session lacks some of their records (none: no cluster is started or reached)."""
    for model, frames, spec in inputs:
        if pending_episodes(model, frames, session, spec, frames.episodes if episodes is None else episodes):
            return connect(address)
    return contextlib.nullcontext()


def _get(ray, refs):
    """ray.get, with a worker's UserError raised as itself (one sentence, not a RayTaskError)."""
    try:
        return ray.get(refs)
    except Exception as err:
        cause = user_error(err)
        if cause is not None:
            raise cause from None
        raise


POLL_S = 1.0  # how often a running dispatch gives `on_progress` the chance to cancel


def _dispatch(ray, actors: list, pending: dict[int, str], on_progress: OnProgress | None) -> list[int]:
    """Keep every actor on one episode at a time until none is left; the episodes done, in order."""
    waiting = collections.deque(pending)
    running: dict = {}

    def send(actor) -> None:
        e = waiting.popleft()
        running[actor.extract.remote(e, pending[e])] = (actor, e)

    total, done = len(pending), []
    if on_progress is not None:
        on_progress(0, total, f"{total} episodes on {len(actors)} Ray workers")
    for a in actors:
        send(a)
    while running:
        ready, _ = ray.wait(list(running), num_returns=1, timeout=POLL_S)
        if not ready:  # an episode can take hours at pi0 size: a cancel (`on_progress` raising) is heard meanwhile
            if on_progress is not None:
                on_progress(len(done), total, f"{len(running)} episodes running on {len(actors)} Ray workers")
            continue
        (ref,) = ready
        actor, e = running.pop(ref)
        num_frames = _get(ray, ref)
        done.append(e)
        if on_progress is not None:
            on_progress(len(done), total, f"episode {e} ({num_frames} frames)")
        if waiting:
            send(actor)
    return sorted(done)
