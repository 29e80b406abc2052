"""Causal head scan: knock out each (layer, head) of the action expert, and each head group, and measure what
changes. Attention maps say where a head looks; a knockout says whether the action needs it.

Open loop, on a dataset's frames: for a cell (one head of one layer, or one head group over the group layers)
the frame's chunk is sampled with and without the knockout from the same noise (`guidedvla.noise.frame_noise`),
so every difference is paired. Distances are RMS over the chunk's valid steps and the dataset's action dims, in
the model's normalised action space (what `sample_actions` returns and the training target `collate(...).actions`
holds: the checkpoint processor's normalisation): `to_original` (knocked vs original chunk) and `to_expert`
(knocked vs the dataset's expert chunk), with `to_expert_change` = to_expert - the original's distance to the
expert (> 0: the knockout moved the chunk away from the demonstration). Each is a mean over frames with a 95%
percentile-bootstrap interval over frames (`BOOTSTRAP` resamples, seeded).

Modes (what a knocked head outputs, before o_proj, at every denoising step):
    zero  0 (`ScaleHeads(scale=0)`), where the head's factor lives (path "auto", `GuidanceConfig.head_reads`);
    mean  its mean output over a reference set of frames (the scanned frames unless given), per denoising step
          and query (`SetHeads`): removes what the head says about this frame, keeps its typical contribution;
    pi0   for a model with a factor branch: the branch head off, so the layer outputs pi0's main attention for
          that head (per head: the branch head zeroed before its gate and o_proj; the fusion's shared bias,
          zero_conv.bias, stays, so a whole layer of pi0 cells equals `ControlOff` up to that bias). Only the
          layers with a branch are scanned.
Head groups (object/skill/depth/free, `probes.grounding.head_groups`) are knocked out over the guided layers
(a plain pi0: the layers a GuidedVLA model of its size would guide, `probe_layers`; pi0 mode: the branch layers).

Cost: the prefix K/V (SigLIP and the LM: most of a `sample_actions` call) are computed once per frame batch and
shared by every cell; cells are stacked along the batch (`SetHeads(where=...)` knocks a different head in each
block of rows), so a scan of L*N heads costs L*N expert-only denoising loops at a large batch
(benchmarks/bench_headscan.py). Each pass also samples the original in its first block of rows (identical
rows of one batch compute alike), so a head with no effect gives exactly 0 at a cost of one block per pass.

Closed loop (`closed_loop`): the top k cells by `to_original` and/or the head groups, each an arm rolled out on
the built-in suite (`guidedvla.rollout.evaluate`, one call per arm) on the same scenes (episode i of a task: seed
`DEFAULT_EVAL_SEED + seed + i`) with the same noise (chunk j of a scene: `frame_noise(seed, scene seed, j)`) as
the unknocked arm; per arm the paired success difference with its 95% interval, the discordant counts, the exact
McNemar p and a power line (`guidedvla.stats.paired`). Each arm is a sessions cell (sweep name `headscan`), run
in this process, a local process pool or on Ray (`probes.sweep.run_tasks`, like the sweeps' cells): an arm's
outcomes do not depend on where it ran (at one torch thread, as the workers run) or beside which others, and a
rerun reads finished arms back.

Sessions cache each cell (namespace `headscan`, one entry per checkpoint, dataset, episodes, stride, seed, steps,
mode, reference set, layer, head): a second scan reads them back. The cells to compute may be split over worker
processes or Ray tasks (each encodes every prefix once for its share; a pass is laid out for all of the scan's
cells, so a cell's numbers do not depend on its share). The scan needs no labels (groups come from the
checkpoint's config), so it runs on any dataset.

```python
result = scan(model, frames, session, episodes=[0, 1], mode="mean")
result["rows"][0]        # the head whose knockout changes the chunk most: layer, head, group, intervals
result["matrix"]["to_original"]   # [L][N], None where not scanned
```
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from guidedvla.atomic import atomic_write_json
from guidedvla.capture import Capture, SetHeads
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from guidedvla.model.pi0 import PrefixCache
from guidedvla.rollout import DEFAULT_EVAL_SEED
from guidedvla.stats import paired
from probes.extract import batch_noise, collate, frames_processor, load_model, model_id
from probes.grounding import head_groups, probe_layers
from sessions import Session

NAMESPACE = "headscan"
SCHEMA = 1
MODES = ("zero", "mean", "pi0")
GROUPS = ("object", "skill", "depth", "free")
CLOSED_LOOP_CELLS = ("top", "groups", "both")
ARMS = "headscan"  # the sessions cells (sweep name) of the closed-loop arms
BOOTSTRAP = 2000
SPACE = (
    "RMS over the chunk's valid steps and the dataset's action dims, in the model's normalised action space "
    "(the checkpoint processor's normalisation)"
)
INTERVAL = f"95% percentile bootstrap over frames ({BOOTSTRAP} resamples)"
Edits = Callable[[int], list]  # denoising step -> interventions


@dataclasses.dataclass(frozen=True)
class Cell:
    """One knockout: `heads` of every layer in `layers`; `group` names a head-group cell (None: one head)."""

    layers: tuple[int, ...]
    heads: tuple[int, ...]
    group: str | None = None

    @property
    def key(self) -> dict:
        if self.group is None:
            return {"layer": self.layers[0], "head": self.heads[0]}
        return {"layer": list(self.layers), "head": self.group}


def cells(model: Pi0Model, mode: str) -> tuple[list[Cell], list[Cell]]:
    """(per-head cells, group cells) that `mode` scans on `model`."""
    if mode not in MODES:
        raise UserError(f"--mode {mode!r} must be one of {', '.join(MODES)}")
    N, depth = model.config.expert.num_heads, model.config.expert.depth
    if mode == "pi0":
        if not model.control_layers:
            raise UserError(
                "--mode pi0 switches a factor branch off head by head, and this checkpoint has none (a plain "
                "pi0); use --mode zero or mean"
            )
        layers, group_layers = model.control_layers, model.control_layers
    else:
        layers, group_layers = tuple(range(depth)), probe_layers(model.guidance, depth)
    heads = [Cell((layer,), (h,)) for layer in layers for h in range(N)]
    names = head_groups(model.guidance, N)
    groups = [
        Cell(tuple(group_layers), tuple(h for h in range(N) if names[h] == g), g)
        for g in GROUPS
        if g in names
    ]
    return heads, groups


def _path(mode: str) -> str:
    return "branch" if mode == "pi0" else "auto"


# --- the denoising loop over a shared prefix -------------------------------------------------------------------


def denoise(
    model: Pi0Model,
    state: torch.Tensor,
    cache: PrefixCache,
    noise: torch.Tensor,
    num_steps: int,
    edits: Edits = lambda k: [],
    capture: Capture | None = None,
):
    """`Pi0Model.sample_actions`' Euler loop (bit for bit) against a prefix encoded once, with step-dependent
    interventions `edits(k)`; returns (chunk [B, A, 32] on the model's device, records of the steps)."""
    B, dt = noise.shape[0], -1.0 / num_steps
    x = noise.to(model.device, torch.float32)
    records = []
    for k in range(num_steps):
        t = torch.tensor(1.0 + k * dt, dtype=torch.float32, device=model.device).expand(B)
        v, rec = model.denoise_step(state, cache, x, t, capture, edits(k))
        if rec is not None:
            records.append(rec)
        x = x + dt * v
    return x, records


def _repeat(cache: PrefixCache, g: int) -> PrefixCache:
    """The prefix cache of a batch stacked g times along the batch (row c*B + b is copy c of frame b)."""

    def rep(t):
        return t.repeat(g, *[1] * (t.dim() - 1))

    depth = None if cache.depth_kv is None else [(rep(k), rep(v)) for k, v in cache.depth_kv]
    return PrefixCache(kv=[(rep(k), rep(v)) for k, v in cache.kv], pad=rep(cache.pad), depth_kv=depth)


def knockout(
    model: Pi0Model, block: Sequence[Cell | None], batch: int, mode: str, means: torch.Tensor | None = None
) -> Edits:
    """The interventions that knock out cell c of `block` in rows c*batch..(c+1)*batch-1 (None: no knockout);
    `means` [K, L, N, Q, H]: the per-step mean head outputs of mode "mean"."""
    N = model.config.expert.num_heads
    layers = sorted({layer for c in block if c is not None for layer in c.layers})
    where = {layer: torch.zeros(len(block) * batch, N, dtype=torch.bool) for layer in layers}
    for i, c in enumerate(block):
        for layer in c.layers if c is not None else ():
            where[layer][i * batch : (i + 1) * batch, list(c.heads)] = True
    zero = torch.zeros(1, 1, 1, 1)

    def edits(k: int) -> list:
        return [
            SetHeads(zero if means is None else means[k, layer][None], "all", [layer], _path(mode), w)
            for layer, w in where.items()
        ]

    return edits


@torch.no_grad()
def head_means(
    model: Pi0Model, frames, items: Sequence[tuple[int, int]], seed: int, num_steps: int, batch_size: int
) -> torch.Tensor:
    """[K, L, N, Q, H]: every head's output (where its factor lives) at each denoising step, averaged over the
    reference frames `items` ((episode, frame) pairs), each sampled from its own noise."""
    capture = Capture(
        layers=range(model.config.expert.depth), heads="all", patterns=False, head_outputs=True,
        depth_patterns=False, skill=False, steps="all",
    )  # fmt: skip
    total, count = None, 0
    for episode, ts in _batches(items, batch_size):
        batch = _collate(frames, episode, ts)
        obs = batch.observation.to(model.device)
        cache = model.encode_prefix(obs)
        noise = batch_noise(model, seed, episode, ts)
        _, recs = denoise(model, obs.state, cache, noise, num_steps, capture=capture)
        part = torch.stack(
            [
                torch.stack([r.at_layer(layer, "head_out")[0].sum(0) for layer in r.layers("head_out")])
                for r in recs
            ]
        )
        total = part if total is None else total + part
        count += len(ts)
    return total / count


# --- the open-loop scan ----------------------------------------------------------------------------------------


def _batches(items: Sequence[tuple[int, int]], size: int):
    """(episode, [frames]) batches of at most `size` frames of one episode each."""
    by_episode: dict[int, list[int]] = {}
    for e, t in items:
        by_episode.setdefault(e, []).append(t)
    for e, ts in by_episode.items():
        for i in range(0, len(ts), size):
            yield e, ts[i : i + size]


def _collate(frames, episode: int, ts: Sequence[int]):
    start = frames.episode_items(episode).start
    return collate(frames, [start + t for t in ts])


def scan_items(
    frames, episodes: Sequence[int] | None, stride: int, what: str = "--episodes"
) -> list[tuple[int, int]]:
    """(episode, frame) of every `stride`-th frame of `episodes` (default: all of the dataset's); `what` names
    the argument in the error of an episode out of range."""
    episodes = list(frames.episodes if episodes is None else episodes)
    bad = [e for e in episodes if e not in frames.episodes]
    if bad:
        raise UserError(
            f"{what} {bad[0]} is out of range: {frames.source.root} has episodes 0..{len(frames.episodes) - 1}"
        )
    if stride < 1:
        raise UserError(f"--stride {stride} must be at least 1")
    return [(e, t) for e in episodes for t in range(0, len(frames.episode_items(e)), stride)]


def _rms(a: torch.Tensor, b: torch.Tensor, valid: torch.Tensor, dims: int) -> torch.Tensor:
    """[B] RMS of a - b over the valid steps ([B, A] bool) and the first `dims` action dims."""
    sq = ((a[..., :dims] - b[..., :dims]) ** 2).mean(-1)
    return (sq * valid).sum(-1).div(valid.sum(-1).clamp_min(1)).sqrt()


def interval(values: np.ndarray, seed: int = 0) -> dict:
    """Mean of `values` and its 95% percentile-bootstrap interval (`BOOTSTRAP` resamples)."""
    values = np.asarray(values, dtype=np.float64)
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), (BOOTSTRAP, len(values)))].mean(1)
    return {
        "mean": float(values.mean()),
        "ci95": [float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))],
    }


def _entry(session: Session, base: dict, cell: Cell | None):
    key = {**base, **(cell.key if cell is not None else {"layer": None, "head": "original"})}
    return session.cache(NAMESPACE, key, schema=SCHEMA)


def _base_key(model, frames, session, episodes, stride, seed, num_steps, mode, reference) -> dict:
    return {
        "checkpoint": model_id(session, model),
        "dataset": session.bind_dataset(frames.source.root),
        "episodes": list(episodes),
        "cameras": [frames.source.source_key(c) if c else "" for c in frames.cameras],
        "processor": hashlib.sha256(frames_processor(frames).to_json().encode()).hexdigest()[:16],
        "stride": stride,
        "seed": seed,
        "num_steps": num_steps,
        "mode": mode,
        "reference": None if reference is None else list(reference),
        **({"dtype": str(model.compute_dtype)} if model.compute_dtype != torch.float32 else {}),
    }


@torch.no_grad()
def knock_batch(
    model: Pi0Model,
    obs,
    noise: torch.Tensor,
    todo: Sequence[Cell],
    mode: str,
    num_steps: int,
    rows_per_pass: int = 256,
    means: torch.Tensor | None = None,
    stack: int | None = None,
):
    """The chunks of one batch of B frames: (original [B, A, 32], {cell: (knocked, its original) [B, A, 32]}
    for each cell in `todo`), on the model's device. The prefix is encoded once; a pass stacks
    rows_per_pass // B copies of the batch: copy 0 unknocked (the original of that pass's cells, computed in the
    batch, so a head without effect differs from it by exactly 0), the others one cell each. `stack`: the cells
    the layout is sized for (default len(todo)); a scan passes all of its cells, so a cell computes alike
    whichever share of them (a worker's, a rerun's) it is computed in."""
    obs = obs.to(model.device)
    B = obs.batch_size
    g = min(max(2, rows_per_pass // B), max(stack or 0, len(todo)) + 1)
    cache = _repeat(model.encode_prefix(obs), g)
    state, noise_g = obs.state.repeat(g, 1), noise.repeat(g, 1, 1)
    blocks = [todo[i : i + g - 1] for i in range(0, len(todo), g - 1)] if todo else [[]]
    base, knocked = None, {}
    for block in blocks:
        slots = [None, *block] + [None] * (g - 1 - len(block))  # a short block keeps the layout
        out, _ = denoise(model, state, cache, noise_g, num_steps, knockout(model, slots, B, mode, means))
        base = out[:B] if base is None else base
        for c, cell in enumerate(block, 1):
            knocked[cell] = (out[c * B : (c + 1) * B], out[:B])
    return base, knocked


def _compute(
    model, frames, items, todo: list[Cell], mode, seed, num_steps, batch_size, rows_per_pass, means, stack,
    progress: Callable[[int], None] = lambda frames: None,
):  # fmt: skip
    """{cell: (to_original [F], to_expert [F])} and the original's to_expert [F] over `items`, in item order;
    `progress(frames)` after each batch of frames."""
    dims = frames_processor(frames).action_norm.size
    out: dict = {c: ([], []) for c in todo}
    original = []
    for episode, ts in _batches(items, batch_size):
        batch = _collate(frames, episode, ts)
        expert = batch.actions.to(model.device)
        valid = ~batch.action_is_pad.to(model.device)
        noise = batch_noise(model, seed, episode, ts)
        base, knocked = knock_batch(
            model, batch.observation, noise, todo, mode, num_steps, rows_per_pass, means, stack
        )
        original.append(_rms(base, expert, valid, dims))
        for cell, (chunk, own) in knocked.items():
            out[cell][0].append(_rms(chunk, own, torch.ones_like(valid), dims))
            out[cell][1].append(_rms(chunk, expert, valid, dims))
        progress(len(ts))
    cat = lambda parts: torch.cat(parts).float().cpu().numpy()  # noqa: E731
    return {c: (cat(a), cat(b)) for c, (a, b) in out.items()}, cat(original)


def _save(session: Session, base: dict, computed: dict, original) -> None:
    """Cache each computed cell (and the original's distances, unless None)."""
    if original is not None:
        _entry(session, base, None).save({"to_expert": original})
    for c, (to_orig, to_exp) in computed.items():
        _entry(session, base, c).save({"to_original": to_orig, "to_expert": to_exp})


def _placed(session: Session, checkpoint, device, dtype) -> Pi0Model:
    """The model a task runs: `checkpoint` itself (in this process) or loaded from its path (a worker)."""
    if isinstance(checkpoint, Pi0Model):
        return checkpoint
    return load_model(session, checkpoint, device=device, dtype=dtype)


def scan_share(
    session_root: str, checkpoint, device, dtype, frames, items, share, base: dict, job: dict
) -> None:
    """A worker's share of a scan: the cells `share` over every frame (each batch's prefix encoded once), cached
    in the session under the scan's key `base`; the share with `job["original"]` caches the original too."""
    session = Session.open(session_root)
    model = _placed(session, checkpoint, device, dtype)
    means = None if job["means"] is None else job["means"].to(model.device)
    computed, original = _compute(
        model, frames, items, share, job["mode"], job["seed"], job["num_steps"], job["batch_size"],
        job["rows_per_pass"], means, job["stack"],
    )  # fmt: skip
    _save(session, base, computed, original if job["original"] else None)


def _checkpoint_path(session: Session, model: Pi0Model) -> str:
    """The file of `model` that a worker process loads (its bound path in the session)."""
    cid = model_id(session, model)
    return next(e["path"] for e in session.reload()["checkpoints"].values() if e["id"] == cid)


def scan(
    model: Pi0Model,
    frames,
    session: Session,
    *,
    episodes: Sequence[int] | None = None,
    mode: str = "zero",
    stride: int = 1,
    seed: int = 0,
    num_steps: int | None = None,
    reference_episodes: Sequence[int] | None = None,
    batch_size: int = 8,
    rows_per_pass: int = 256,
    workers: int = 0,
    ray_address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """The open-loop scan of every cell `mode` knocks out (`cells`) on every `stride`-th frame of `episodes`
    (an `open_frames` FrameDataset; default all), cached per cell in `session`. `reference_episodes`: the
    frames mode "mean" averages over (default: the scanned frames). The cells to compute run in this process
    (workers 0 or 1), split over a local pool of `workers` processes or over Ray tasks at `ray_address`
    (`probes.sweep.run_tasks`; each worker encodes each prefix once for its share), with the same numbers.
    `progress(done, total)` counts knockouts (cell x frame) computed, from (0, total) on; it may raise to stop
    the scan (in a pool, the shares finished by then stay cached). Returns a JSON-able dict: `matrix` (to_original,
    to_expert_change: [L][N] means, None where not scanned), `rows` (per-head cells ranked by to_original, with
    intervals), `groups`, `original` (the unknocked chunk's distance to the expert), `timing` (cells computed /
    read back, seconds)."""
    from probes.sweep import run_tasks

    started = time.perf_counter()
    heads, groups = cells(model, mode)
    items = scan_items(frames, episodes, stride)
    episodes = sorted({e for e, _ in items})
    num_steps = int(num_steps or model.config.num_steps)
    if reference_episodes is not None and mode != "mean":
        raise UserError("--reference-episodes is what --mode mean averages over; drop it or pass --mode mean")
    reference = None if reference_episodes is None else sorted(reference_episodes)
    base = _base_key(model, frames, session, episodes, stride, seed, num_steps, mode, reference)
    found = {c: _entry(session, base, c).load() for c in [None, *heads, *groups]}
    todo = [c for c in [*heads, *groups] if found[c] is None]
    total, done = len(todo) * len(items), 0
    if progress is not None:
        progress(0, total)
    if todo or found[None] is None:
        means = None
        if mode == "mean":
            ref_items = (
                items if reference is None else scan_items(frames, reference, stride, "--reference-episodes")
            )
            means = head_means(model, frames, ref_items, seed, num_steps, batch_size).to(model.device)
        stack = len(heads) + len(groups)
        if ray_address is None and workers <= 1:

            def step(n: int) -> None:
                nonlocal done
                done += n * len(todo)
                if progress is not None:
                    progress(done, total)

            computed, original = _compute(
                model, frames, items, todo, mode, seed, num_steps, batch_size, rows_per_pass, means, stack, step
            )  # fmt: skip
            _save(session, base, computed, original)
        else:
            k = max(1, min(workers if workers > 1 else 2, len(todo)))  # Ray: two shares unless more asked
            shares = [todo[i::k] for i in range(k)] if todo else [[]]
            job = {
                "mode": mode, "seed": seed, "num_steps": num_steps, "batch_size": batch_size,
                "rows_per_pass": rows_per_pass, "means": None if means is None else means.cpu(), "stack": stack,
            }  # fmt: skip
            path, device, dtype = _checkpoint_path(session, model), str(model.device), model.compute_dtype
            common = (str(session.root), path, device, dtype, frames, items)
            args = [(*common, share, base, job | {"original": i == 0}) for i, share in enumerate(shares)]

            def finished(i: int) -> None:
                nonlocal done
                done += len(shares[i]) * len(items)
                if progress is not None:
                    progress(done, total)

            errors = run_tasks(scan_share, args, [f"cells {s[0].key if s else '-'}.." for s in shares],
                               workers, ray_address, on_done=finished)  # fmt: skip
            if errors:
                raise RuntimeError(f"the head scan's workers failed: {errors[0]}")
        found = {c: _entry(session, base, c).load() for c in found}
    original = found[None].tensors["to_expert"]

    def summary(c: Cell) -> dict:
        t = found[c].tensors
        return {
            "to_original": interval(t["to_original"], seed),
            "to_expert": interval(t["to_expert"], seed),
            "to_expert_change": interval(t["to_expert"] - original, seed),
        }

    names = head_groups(model.guidance, model.config.expert.num_heads)
    rows = [
        {"layer": c.layers[0], "head": c.heads[0], "group": names[c.heads[0]], **summary(c)} for c in heads
    ]
    L, N = model.config.expert.depth, model.config.expert.num_heads
    matrix = {k: [[None] * N for _ in range(L)] for k in ("to_original", "to_expert_change")}
    for r in rows:
        for k in matrix:
            matrix[k][r["layer"]][r["head"]] = r[k]["mean"]
    return {
        "mode": mode,
        "path": _path(mode),
        "episodes": episodes,
        "frames": len(items),
        "stride": stride,
        "seed": seed,
        "num_steps": num_steps,
        "reference_episodes": reference,
        "space": SPACE,
        "interval": INTERVAL,
        "head_groups": names,
        "original": {"to_expert": interval(original, seed)},
        "matrix": matrix,
        "rows": sorted(rows, key=lambda r: -r["to_original"]["mean"]),
        "groups": [
            {"group": c.group, "layers": list(c.layers), "heads": list(c.heads), **summary(c)} for c in groups
        ],
        "timing": {
            "cells_computed": len(todo),
            "cells_cached": len(heads) + len(groups) - len(todo),
            "seconds": time.perf_counter() - started,
        },
    }


# --- closed loop -----------------------------------------------------------------------------------------------


class ScanPolicy:
    """The model under one knockout (`cell`; None: unknocked) for closed-loop rollouts, evaluated with
    `noise_seed=seed`: chunk j of the scene with seed s is sampled from `frame_noise(seed, s, j)`, so every arm sees
    the same noise on the same scene whatever it does and in whichever process it runs. `trace(i)`: a digest of
    every chunk episode i was given (two runs of an arm that acted alike have equal traces)."""

    def __init__(self, model: Pi0Model, cell: Cell | None, mode: str, num_steps: int, means=None):
        self.model, self.cell, self.mode, self.num_steps, self.means = model, cell, mode, num_steps, means
        self.specs: list = []
        self.digests: dict[int, hashlib._Hash] = {}

    def on_batch(self, specs) -> None:
        self.specs = list(specs)

    @property
    def config(self):
        return self.model.config

    @torch.no_grad()
    def sample_actions(self, obs, noise: torch.Tensor, **_) -> torch.Tensor:
        home, obs = obs.images.device, obs.to(self.model.device)
        edits = knockout(self.model, [self.cell], len(self.specs), self.mode, self.means)
        cache = self.model.encode_prefix(obs)
        chunk, _ = denoise(self.model, obs.state, cache, noise, self.num_steps, edits)
        for spec, row in zip(self.specs, chunk.float().cpu().numpy(), strict=True):
            self.digests.setdefault(spec.index, hashlib.sha256()).update(row.tobytes())
        return chunk.to(home)

    def trace(self, index: int) -> str:
        return self.digests[index].hexdigest()[:16]


def arm_params(session: Session, model: Pi0Model, frames, result: dict, cell: Cell | None, tasks, episodes,
               max_steps, env_workers) -> dict:  # fmt: skip
    """Everything a closed-loop arm's outcomes depend on (its sessions cell's params). The original arm (None)
    knocks nothing, so it does not depend on the mode and is shared by the scans of every mode."""
    params = {
        "checkpoint": model_id(session, model),
        "processor": hashlib.sha256(frames_processor(frames).to_json().encode()).hexdigest()[:16],
        "tasks": list(tasks),
        "episodes": episodes,
        "seed": result["seed"],
        "noise": "frame_noise(seed, scene seed, chunk)",  # = rollout's ROLLOUT_NOISE with noise_seed=seed
        "num_steps": result["num_steps"],
        "max_steps": max_steps,
        # the policy's batch is the env workers' episodes: another batch rounds alike only to float32
        "env_workers": min(env_workers, len(tasks) * episodes),
        "cell": "original" if cell is None else cell.key,
        **({"dtype": str(model.compute_dtype)} if model.compute_dtype != torch.float32 else {}),
    }
    if cell is not None:
        params["mode"] = result["mode"]
        if result["mode"] == "mean":
            params["reference"] = {
                "dataset": session.bind_dataset(frames.source.root),
                "episodes": result["reference_episodes"] or result["episodes"],
                "stride": result["stride"],
            }
    return params


def run_arm(session_root: str, checkpoint, device, dtype, processor, cell: Cell | None, params: dict, means):
    """Roll out one arm (the knockout `cell` of `params`) unless it is done or a live process runs it, and
    store each scene's outcome in its sessions cell: scenes, success, steps, trace. An arm that raises is marked
    failed (the next claim runs it again)."""
    from guidedvla import rollout

    session = Session.open(session_root)
    arm = session.cell(ARMS, params)
    if not arm.claim():
        return
    try:
        started = time.perf_counter()
        model = _placed(session, checkpoint, device, dtype)
        means = None if means is None else means.to(model.device)
        policy = ScanPolicy(model, cell, params.get("mode", "zero"), params["num_steps"], means)
        res = rollout.evaluate(
            policy, processor, params["tasks"], episodes=params["episodes"],
            seed=DEFAULT_EVAL_SEED + params["seed"], workers=params["env_workers"],
            max_steps=params["max_steps"], progress=False, noise_seed=params["seed"],
        )  # fmt: skip
        arm.finish(
            {
                "scenes": [[e["task"], e["condition"], e["seed"]] for e in res.episodes],
                "success": [bool(e["success"]) for e in res.episodes],
                "steps": [int(e["steps"]) for e in res.episodes],
                "trace": [policy.trace(e["index"]) for e in res.episodes],
                "seconds": time.perf_counter() - started,
            }
        )
    except BaseException as err:
        arm.fail(f"{type(err).__name__}: {err}")
        raise


def closed_loop(
    model: Pi0Model,
    frames,
    result: dict,
    *,
    session: Session,
    episodes: int,
    top_k: int | None = None,
    cells: str = "top",
    max_steps: int | None = None,
    tasks: Sequence[str] | None = None,
    workers: int = 2,
    ray_address: str | None = None,
) -> dict:
    """Closed-loop success of knockouts from an open-loop `result` (from `scan` on `frames`) against the
    unknocked model, on the built-in suite's `tasks` (default: the dataset's, `task_name`), `episodes` scenes
    each, paired by scene and noise. `cells`: "top" (the `top_k` per-head cells by to_original), "groups" (the
    head groups over the group layers, `result["groups"]`: do the object heads carry causal weight?) or "both".

    Each arm (the original included) is a sessions cell (`arm_params`): finished arms are read back, an
    interrupted run resumes with the arms it lacks. Arms run in this process (workers 0 or 1), in a local pool of
    `workers` processes or as Ray tasks at `ray_address` (`probes.sweep.run_tasks`); each arm is one `evaluate`
    (its env workers batch the policy), so an arm computes alike alone or beside others. Per knockout
    (`rows` for heads, `groups`): both success rates, the paired difference knockout - original with its 95%
    interval, the discordant counts, the exact McNemar p and the power line (`guidedvla.stats.paired`)."""
    from guidedvla import rollout
    from probes.sweep import dataset_tasks, run_tasks

    if cells not in CLOSED_LOOP_CELLS:
        raise UserError(f"--closed-loop-cells {cells!r} must be one of {', '.join(CLOSED_LOOP_CELLS)}")
    if episodes < 1 or (cells != "groups" and (top_k is None or top_k < 1)):
        raise UserError(f"--closed-loop-cells {cells} needs --top-k and --closed-loop-episodes of at least 1")
    started = time.perf_counter()
    mode, seed, num_steps = result["mode"], result["seed"], result["num_steps"]
    processor = frames_processor(frames)
    rollout.check_suite_fit(processor)
    tasks = list(tasks or dataset_tasks(frames.source))
    top = result["rows"][:top_k] if cells != "groups" else []
    groups = result["groups"] if cells != "top" else []
    knocks = [Cell((r["layer"],), (r["head"],)) for r in top]
    knocks += [Cell(tuple(g["layers"]), tuple(g["heads"]), g["group"]) for g in groups]
    env_workers = rollout.DEFAULT_EVAL_WORKERS
    arms = {c: arm_params(session, model, frames, result, c, tasks, episodes, max_steps, env_workers)
            for c in [None, *knocks]}  # fmt: skip
    pending = [c for c, p in arms.items() if session.cell(ARMS, p).status != "done"]
    means = None
    if mode == "mean" and any(c is not None for c in pending):
        ref = result["reference_episodes"] or result["episodes"]
        items = scan_items(frames, ref, result["stride"])
        means = head_means(model, frames, items, seed, num_steps, 8).cpu()
    inline = ray_address is None and workers <= 1
    checkpoint = model if inline else _checkpoint_path(session, model)
    device, dtype = str(model.device), model.compute_dtype
    args = [(str(session.root), checkpoint, device, dtype, processor, c, arms[c], means) for c in pending]
    label = lambda c: "original" if c is None else json.dumps(c.key)  # noqa: E731
    errors = run_tasks(run_arm, args, [label(c) for c in pending], workers, ray_address)
    states = {c: session.cell(ARMS, p).state() for c, p in arms.items()}
    failed = [f"{label(c)}: {s['error']}" for c, s in states.items() if s["status"] != "done"]
    if errors or failed:
        raise RuntimeError(f"closed-loop arms did not finish ({(errors or failed)[0]}); run again to resume")
    base = states[None]["result"]

    def compare(cell: Cell) -> dict:
        arm = states[cell]["result"]
        if arm["scenes"] != base["scenes"]:
            raise RuntimeError("the arms of one closed loop ran different scenes: their pairing is broken")
        s = paired(base["success"], arm["success"])
        return {
            "scenes": s["n"],
            "success_original": s["a"],
            "success_knockout": s["b"],
            "difference": s["difference"],
            "original_only": s["a_only"],
            "knockout_only": s["b_only"],
            "mcnemar_p": s["mcnemar_p"],
            "scenes_needed": s["scenes_needed"],
            "power": s["power"],
        }

    rows = [{"layer": r["layer"], "head": r["head"], "group": r["group"], **compare(c)}
            for r, c in zip(top, knocks[: len(top)], strict=True)]  # fmt: skip
    group_rows = [{"group": g["group"], "layers": g["layers"], "heads": g["heads"], **compare(c)}
                  for g, c in zip(groups, knocks[len(top):], strict=True)]  # fmt: skip
    return {
        "tasks": tasks,
        "episodes_per_task": episodes,
        "max_steps": max_steps,
        "cells": cells,
        "interval": "95% Agresti-Min interval of the paired difference; exact two-sided McNemar p",
        "rows": rows,
        "groups": group_rows,
        "timing": {
            "arms_computed": len(pending),
            "arms_cached": len(arms) - len(pending),
            "seconds": time.perf_counter() - started,
        },
    }


# --- output ----------------------------------------------------------------------------------------------------


def heatmap(result: dict, out: Path) -> str:
    """headscan.png: the layer x head matrices of `result` (blank where not scanned); returns the file name."""
    from probes.report import _plt, _save

    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    panels = (
        ("to_original", "distance to the original chunk"),
        ("to_expert_change", "change of distance to expert"),
    )
    for ax, (key, title) in zip(axes, panels, strict=True):
        m = np.array(
            [[np.nan if v is None else v for v in row] for row in result["matrix"][key]], dtype=float
        )
        im = ax.imshow(m, aspect="auto", cmap="viridis" if key == "to_original" else "coolwarm")
        if key != "to_original" and np.isfinite(m).any():
            lim = float(np.nanmax(np.abs(m))) or 1.0
            im.set_clim(-lim, lim)
        ax.set_xlabel("head")
        ax.set_ylabel("expert layer")
        groups = result["head_groups"]
        ax.set_xticks(range(len(groups)), [f"{h}\n{g[:3]}" for h, g in enumerate(groups)], fontsize=7)
        ax.set_title(f"{title} ({result['mode']})", fontsize=9)
        fig.colorbar(im, ax=ax)
    return _save(fig, out, "headscan")


def write(result: dict, out: str | Path) -> tuple[Path, Path]:
    """headscan.json and headscan.png in `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    json.dumps(result, allow_nan=False)  # every number finite
    atomic_write_json(out / "headscan.json", result)
    return out / "headscan.json", out / heatmap(result, out)
