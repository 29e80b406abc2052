"""Sparse autoencoders on the action path: which sparse features a place carries, what they track (skill, object
mass, task) and what the chunk does when one is added or clamped.

Places (`--place`):
    skill / skill.L     the skill heads' per-head outputs before o_proj at expert layer L (`skill`: the last of
                        `probe_layers`: the guided layers, or on a plain pi0 those a GuidedVLA model of its size
                        would guide), each averaged over the action queries as the skill classifier pools them,
                        heads concatenated: one token [n_skill * H] per (frame, denoising step). These are
                        `EpisodeRecord.head_out[t, k, L, skill heads]`: the SAE trains from the session's cached
                        records, no new forward pass where the report extracted already.
    expert.L.residual   the expert's residual stream after layer L, one token [D] per (frame, step, action
                        query): one more pass per episode (`Capture(residual=True)`), cached in the session.
One layer per SAE, because a live replacement must be computed from that layer's output before the next reads it.

The SAE is TopK (Gao et al. 2024, "Scaling and evaluating sparse autoencoders"): z = ReLU(TopK_k(W_enc (x/s -
b_dec) + b_enc)), x_hat = s (W_dec z + b_dec), W_dec's columns unit norm (renormalised after every step, their
gradient's parallel part removed), Adam on the MSE, AuxK loss on the dead features' top pre-activations; s is a
scalar input scale (the centred activations' mean squared norm becomes 1) so one learning rate fits every model.
CPU, float32, deterministic given the seed.

```python
model = load_model(session, "demo:guidedvla"); frames = open_frames("demo:data", model)
acts = collect(model, frames, session, "skill")              # Activations (tokens, where each came from, records)
trained, report = analyse(model, frames, acts, SAEConfig(width=64, k=4))   # report: JSON-able dict (sae.json)
save("out", trained, acts.place, report); sae, place, config = load("out")
episode_activation(sae, acts, episode=0, feature=3)          # [T] the feature browser's curve
what_if(model, frames, 0, [5], sae, place, feature=3, add=2.0)   # {"original", "steered"} chunks [B, A, D]
```

In the model, `shift(sae, place, ...)` is the intervention (guidedvla.capture `ShiftHeads` for the skill place,
`ShiftResidual` for the residual) that puts the SAE's reconstruction in place of the activation, adds
a * W_dec[:, f], or clamps feature f, live at every denoising step.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from torch import nn

from guidedvla.capture import RESIDUAL, Capture, ShiftHeads, ShiftResidual, parse_place, residual_place
from guidedvla.errors import UserError
from guidedvla.losses import flow_matching_loss
from guidedvla.model import Pi0Model
from probes.extract import (
    EpisodeRecord,
    ExtractSpec,
    batch_noise,
    collate,
    extract_episode,
    frames_processor,
    missing_labels,
    model_id,
    sample,
)
from probes.grounding import frame_masses, head_groups, probe_layers
from probes.skill import one_thread, split_by_episode
from sessions import Session

SAE_FILE, REPORT_FILE = "sae.safetensors", "sae.json"
ACTIVATION = {
    "skill": "the skill heads' outputs before o_proj, each averaged over the action queries, heads concatenated; "
    "one token per frame and denoising step",
    "residual": "the expert's residual stream after the layer; one token per frame, denoising step and action query",
}

# --- the place ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Place:
    """Where the SAE reads at expert layer `layer`: kind "skill" (the skill heads `heads`, pooled over the
    action queries: one token per frame and step) or "residual" (the residual stream after the layer, one
    token per frame, step and action query)."""

    kind: str
    layer: int
    heads: tuple[int, ...] = ()

    @property
    def name(self) -> str:
        return f"skill.{self.layer}" if self.kind == "skill" else residual_place(self.layer)


def place_syntax(text: str) -> tuple[str, int | None]:
    """(kind, layer or None for the default) of `skill`, `skill.L` or `expert.L.residual` (UserError else)."""
    parts = text.split(".")
    if parts[0] == "skill" and len(parts) <= 2 and (len(parts) == 1 or parts[1].isdigit()):
        return "skill", int(parts[1]) if len(parts) == 2 else None
    try:
        layer, kind = parse_place(text)
    except ValueError:
        kind = None
    if kind != RESIDUAL:
        raise UserError(
            f"--place {text!r} must be skill, skill.L (the skill heads of expert layer L) or expert.L.residual"
        )
    return "residual", layer


def resolve_place(model: Pi0Model, text: str) -> Place:
    """`skill` (the last guided layer), `skill.L` or `expert.L.residual` on `model` (UserError otherwise)."""
    depth, N = model.config.expert.depth, model.config.expert.num_heads
    kind, layer = place_syntax(text)
    layer = probe_layers(model.guidance, depth)[-1] if layer is None else layer
    if not 0 <= layer < depth:
        raise UserError(
            f"--place {text}: expert layer {layer} is not among the model's layers 0..{depth - 1}"
        )
    if kind == "residual":
        return Place(kind, layer)
    heads = tuple(h for h, g in enumerate(head_groups(model.guidance, N)) if g == "skill")
    if not heads:
        raise UserError(f"--place {text}: the model's head partition has no skill heads")
    return Place(kind, layer, heads)


# --- activations -------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Activations:
    """The place's tokens in (episode, frame, step, query) order, where each came from, and the episodes'
    records (the labels per frame). A skill token has query -1 (pooled over the action queries)."""

    place: Place
    x: np.ndarray  # [M, d] float32
    episode: np.ndarray  # [M] int64
    frame: np.ndarray  # [M] int64
    step: np.ndarray  # [M] int64
    records: list[EpisodeRecord]

    @property
    def dim(self) -> int:
        return int(self.x.shape[1])


def place_activations(record: EpisodeRecord, place: Place) -> np.ndarray:
    """[T, K, n * H]: the skill place's pooled head outputs at every frame and captured step of a record."""
    ho = record.head_out[:, :, record.rows([place.layer])[0]][:, :, list(place.heads)]  # [T, K, n, H]
    return ho.reshape(*ho.shape[:2], -1).astype(np.float32)


RESIDUAL_NAMESPACE, RESIDUAL_SCHEMA = "sae-residual", 1


@torch.no_grad()
def residual_activations(
    model: Pi0Model, frames, episode: int, layer: int, session: Session, spec: ExtractSpec
) -> np.ndarray:
    """[T, K, A, D]: the residual stream after expert `layer` at the action queries, every frame and captured
    step of `spec` (the extraction's noise), cached in `session`."""
    entry = session.cache(
        RESIDUAL_NAMESPACE,
        {
            "checkpoint": model_id(session, model),
            "dataset": session.bind_dataset(frames.source.root),
            "episode": int(episode),
            "cameras": [frames.source.source_key(c) if c else "" for c in frames.cameras],
            "layer": int(layer),
            "capture": spec.key(),
        },
        schema=RESIDUAL_SCHEMA,
    )
    found = entry.load()
    if found is not None:
        return np.asarray(found.tensors["residual"])
    items = frames.episode_items(episode)
    capture = Capture(
        layers=[layer],
        heads=(),
        patterns=False,
        depth_patterns=False,
        skill=False,
        residual=True,
        steps="all",
    )
    rows, out = model.key_layout().action_rows, []
    for b in range(items.start, items.stop, spec.batch_size):
        batch = collate(frames, range(b, min(b + spec.batch_size, items.stop)))
        noise = batch_noise(model, spec.seed, episode, batch.frame_index.tolist())
        steps = 1 if spec.steps == "first" else spec.num_steps or model.config.num_steps
        _, trace = model.sample_actions(batch.observation, noise, steps, capture=capture)
        taken = trace.steps[:1] if spec.steps == "first" else trace.steps
        out.append(torch.stack([r.get(residual_place(layer), "residual")[:, rows] for r in taken], 1))
    residual = torch.cat(out).float().numpy()
    entry.save({"residual": residual}, {"episode": int(episode), "layer": int(layer)})
    return residual


def collect(
    model: Pi0Model,
    frames,
    session: Session,
    place: str | Place,
    episodes: Sequence[int] | None = None,
    spec: ExtractSpec | None = None,
    progress: bool = False,
) -> Activations:
    """The place's activations over `episodes` (default all). The labels and the skill place come from the
    session's records (extracted and cached once where the session lacks them; `spec` default: the report's,
    every step of sample_actions); the residual place runs the model once more per episode (cached too)."""
    place = resolve_place(model, place) if isinstance(place, str) else place
    spec = spec or ExtractSpec()
    records = [
        extract_episode(model, frames, e, session, spec, progress=progress)
        for e in (frames.episodes if episodes is None else episodes)
    ]
    if not records:
        raise UserError("no episodes to collect activations from; pass a dataset with at least one episode")
    xs, meta = [], []
    for r in records:
        if place.kind == "skill":
            a = place_activations(r, place)[:, :, None]  # [T, K, 1, d]
        else:
            a = residual_activations(model, frames, r.episode, place.layer, session, spec)  # [T, K, A, D]
        T, K, A = a.shape[:3]
        xs.append(a.reshape(T * K * A, -1))
        t, k, _ = np.meshgrid(np.arange(T), np.arange(K), np.arange(A), indexing="ij")
        meta.append(np.stack([np.full(T * K * A, r.episode), t.ravel(), k.ravel()]))
    m = np.concatenate(meta, 1).astype(np.int64)
    return Activations(place, np.concatenate(xs), m[0], m[1], m[2], records)


# --- the SAE -----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SAEConfig:
    """TopK SAE training. dead_tokens: a feature with no activation over the last this many training tokens is
    dead (Gao et al. use 10M tokens at LM scale; datasets here hold 1e3-1e6). aux_k: latents of the AuxK loss
    (0: none), weighted aux_coef."""

    width: int
    k: int
    steps: int = 2000
    batch_size: int = 256
    lr: float = 1e-3
    seed: int = 0
    dead_tokens: int = 20_000
    aux_k: int = 32
    aux_coef: float = 1 / 32

    def __post_init__(self):
        if self.width < 1 or not 1 <= self.k <= self.width:
            raise UserError(f"--k {self.k} must lie in 1..--width ({self.width})")
        if self.steps < 1 or self.batch_size < 1:
            raise UserError(f"--steps {self.steps} and the batch size {self.batch_size} must be at least 1")


class TopKSAE(nn.Module):
    """x [M, d] -> codes z [M, width] with exactly k non-negative entries per row (fewer only where a top-k
    pre-activation is <= 0) -> x_hat [M, d]. Weights float32 on the CPU."""

    def __init__(
        self, dim: int, width: int, k: int, scale: float = 1.0, generator: torch.Generator | None = None
    ):
        super().__init__()
        w = torch.randn(dim, width, generator=generator)
        w = w / w.norm(dim=0, keepdim=True)
        self.W_dec = nn.Parameter(w)  # [d, width], unit-norm columns (atoms)
        self.W_enc = nn.Parameter(w.T.clone())  # [width, d], tied at init (Gao et al.)
        self.b_enc = nn.Parameter(torch.zeros(width))
        self.b_dec = nn.Parameter(torch.zeros(dim))  # the pre-bias, subtracted before encoding
        self.k = int(k)
        self.register_buffer("scale", torch.tensor(float(scale)))
        self.register_buffer("mean", torch.zeros(dim))  # the training activations' mean (mean ablation)

    @property
    def width(self) -> int:
        return int(self.W_dec.shape[1])

    def pre(self, x: torch.Tensor) -> torch.Tensor:
        return (x / self.scale - self.b_dec) @ self.W_enc.T + self.b_enc

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return topk_codes(self.pre(x), self.k)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return (z @ self.W_dec.T + self.b_dec) * self.scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode(x))

    @torch.no_grad()
    def normalise(self) -> None:
        self.W_dec /= self.W_dec.norm(dim=0, keepdim=True).clamp_min(1e-12)


def topk_codes(pre: torch.Tensor, k: int) -> torch.Tensor:
    """ReLU of the k largest entries per row of pre [M, width], zeros elsewhere."""
    values, index = pre.topk(k, dim=-1)
    return torch.zeros_like(pre).scatter(-1, index, values.relu())


@dataclasses.dataclass
class Trained:
    sae: TopKSAE
    config: SAEConfig
    dead: np.ndarray  # [width] bool: no activation over the last dead_tokens training tokens
    seconds: float
    losses: list[float]  # the MSE (scaled units) every 100 steps


def train_sae(x: np.ndarray, config: SAEConfig) -> Trained:
    """Fit a TopK SAE to activations x [M, d] (deterministic given config.seed; one CPU thread)."""
    if x.ndim != 2 or len(x) == 0 or not np.isfinite(x).all():
        raise UserError(
            f"SAE activations must be a finite, non-empty [tokens, dim] array, got shape {x.shape}"
        )
    started = time.perf_counter()
    gen = torch.Generator().manual_seed(config.seed)
    data = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    mean = data.mean(0)
    scale = float((data - mean).pow(2).sum(1).mean().sqrt().clamp_min(1e-8))
    with one_thread():
        sae = TopKSAE(data.shape[1], config.width, config.k, scale, gen)
        with torch.no_grad():
            sae.b_dec.copy_(mean / scale)
            sae.mean.copy_(mean)
        opt = torch.optim.Adam(sae.parameters(), lr=config.lr)
        since_fired = torch.zeros(config.width, dtype=torch.long)
        losses = []
        for step in range(config.steps):
            batch = data[torch.randint(0, len(data), (config.batch_size,), generator=gen)] / scale
            pre = (batch - sae.b_dec) @ sae.W_enc.T + sae.b_enc
            z = topk_codes(pre, config.k)
            recon = z @ sae.W_dec.T + sae.b_dec
            mse = (recon - batch).pow(2).mean()
            loss = mse
            dead = since_fired >= config.dead_tokens
            if config.aux_k and dead.any():
                # AuxK: the dead features' top pre-activations reconstruct the residual the live ones leave
                aux = topk_codes(pre.masked_fill(~dead, -torch.inf), min(config.aux_k, int(dead.sum())))
                residual = (batch - recon).detach()
                aux_mse = (aux.nan_to_num(0.0) @ sae.W_dec.T - residual).pow(2).mean()
                loss = loss + config.aux_coef * aux_mse / residual.pow(2).mean().clamp_min(1e-12)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            with torch.no_grad():  # drop the gradient along each atom: the step keeps the norms (Gao et al.)
                g, w = sae.W_dec.grad, sae.W_dec
                g -= w * (g * w).sum(0, keepdim=True)
            opt.step()
            sae.normalise()
            fired = (z > 0).any(0)
            since_fired = torch.where(fired, 0, since_fired + config.batch_size)
            if step % 100 == 0 or step == config.steps - 1:
                losses.append(float(mse.detach()))
    return Trained(
        sae.eval(), config, (since_fired >= config.dead_tokens).numpy(), time.perf_counter() - started, losses
    )


@torch.no_grad()
def codes(sae: TopKSAE, x: np.ndarray) -> np.ndarray:
    """[M, width] feature activations of activations x [M, d]."""
    return sae.encode(torch.from_numpy(np.asarray(x, dtype=np.float32))).numpy()


@torch.no_grad()
def variance_explained(sae: TopKSAE, x: np.ndarray) -> float:
    """1 - sum |x - x_hat|^2 / sum |x - mean(x)|^2 over the tokens of x."""
    t = torch.from_numpy(np.asarray(x, dtype=np.float32))
    residual = (sae(t) - t).pow(2).sum()
    total = (t - t.mean(0)).pow(2).sum().clamp_min(1e-12)
    return float(1 - residual / total)


# --- interventions -----------------------------------------------------------------------------------------


def _edit(place: Place, delta: Callable[[torch.Tensor], torch.Tensor]) -> ShiftHeads | ShiftResidual:
    """The intervention that adds delta(x) [M, d] to the place's tokens x [M, d] in the live model."""

    def tokens(value: torch.Tensor) -> torch.Tensor:  # skill: pooled [B, n, H]; residual: [B, A, D]
        if place.kind == "skill" and value.shape[1] != len(place.heads):
            raise ValueError(
                f"{place.name}: {value.shape[1]} heads at one place, the SAE reads {place.heads}"
            )
        x = value.float().reshape(-1, value.shape[-1] * (len(place.heads) if place.kind == "skill" else 1))
        return delta(x.cpu()).reshape(value.shape).to(value.device)  # the SAE lives on the CPU

    if place.kind == "skill":
        return ShiftHeads(tokens, heads=place.heads, layers=(place.layer,), path="auto")
    return ShiftResidual(tokens, layer=place.layer)


def shift(
    sae: TopKSAE,
    place: Place,
    *,
    replace: bool = False,
    feature: int | None = None,
    add: float | None = None,
    clamp: float | None = None,
) -> ShiftHeads | ShiftResidual:
    """The intervention at `place`: replace=True puts the SAE's reconstruction in place of the activation (the
    reconstruction's loss change); add=a adds a * W_dec[:, feature] (steering); clamp=v sets feature's
    activation to v (the activation moves by (v - z_f) * W_dec[:, f], z_f its live value). Live at every
    denoising step."""
    if replace == (feature is not None) or (feature is not None and (add is None) == (clamp is None)):
        raise ValueError("shift() takes replace=True, or a feature with exactly one of add= / clamp=")
    if feature is not None and not 0 <= feature < sae.width:
        raise UserError(f"feature {feature} is out of range 0..{sae.width - 1}")
    if replace:
        return _edit(place, lambda x: sae(x) - x)
    atom = (sae.W_dec[:, feature] * sae.scale).detach()
    if add is not None:
        return _edit(place, lambda x: (add * atom).expand_as(x))
    return _edit(place, lambda x: (clamp - sae.encode(x)[:, feature, None]) * atom)


def mean_shift(sae: TopKSAE, place: Place) -> ShiftHeads | ShiftResidual:
    """The activation replaced by its training mean: the ablation the SAE's loss change is measured against."""
    return _edit(place, lambda x: sae.mean - x)


@torch.no_grad()
def fm_losses(
    model: Pi0Model,
    frames,
    episodes: Sequence[int],
    sae: TopKSAE,
    place: Place,
    *,
    seed: int = 0,
    max_frames: int = 128,
    batch_size: int = 16,
) -> dict[str, float]:
    """Flow-matching loss (real action dims, non-padded steps) on up to `max_frames` frames of `episodes`, the
    same noise and times (Beta, seeded) for: the model as it is, the SAE's reconstruction in place of the
    activation, and the activation replaced by its training mean; `recovered` = (mean_ablation - sae) /
    (mean_ablation - clean), 1 when the SAE loses nothing the activation carries."""
    items = np.concatenate([np.arange(r.start, r.stop) for r in map(frames.episode_items, episodes)])
    items = items[np.unique(np.linspace(0, len(items) - 1, min(max_frames, len(items))).astype(int))]
    dims = frames_processor(frames).action_norm.size
    runs = {"clean": [], "sae": [], "mean_ablation": []}
    edits = {"clean": [], "sae": [shift(sae, place, replace=True)], "mean_ablation": [mean_shift(sae, place)]}
    rng = np.random.default_rng(seed)
    for b in range(0, len(items), batch_size):
        batch = collate(frames, items[b : b + batch_size])
        noise = torch.stack(
            [
                batch_noise(model, seed, int(e), [int(t)])[0]
                for e, t in zip(batch.episode_index, batch.frame_index, strict=True)
            ]
        )
        t = torch.from_numpy(rng.beta(1.5, 1.0, len(noise)) * 0.999 + 0.001).float()  # the training times
        for name, intervene in edits.items():
            out = model.forward(batch.observation, batch.actions, noise, t, intervene=intervene)
            fm = flow_matching_loss(out.loss.cpu(), dims, batch.action_is_pad)
            runs[name].append((float(fm), len(noise)))
    mean = {k: sum(v * n for v, n in r) / sum(n for _, n in r) for k, r in runs.items()}
    gap = mean["mean_ablation"] - mean["clean"]
    return mean | {
        "recovered": (mean["mean_ablation"] - mean["sae"]) / gap if abs(gap) > 1e-12 else None,
        "frames": len(items),
    }


@torch.no_grad()
def what_if(
    model: Pi0Model,
    frames,
    episode: int,
    frame_indices: Sequence[int],
    sae: TopKSAE,
    place: Place,
    feature: int,
    *,
    add: float | None = None,
    clamp: float | None = None,
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """The action chunks [B, A, D] (dataset units) of some frames with feature `feature` added (a * W_dec[:, f])
    or clamped, against the original (the frames' own extraction noise, so only the edit differs)."""
    edit = shift(sae, place, feature=feature, add=add, clamp=clamp)
    return {
        "original": sample(model, frames, episode, frame_indices, seed=seed),
        "steered": sample(model, frames, episode, frame_indices, [edit], seed=seed),
    }


# --- what the features track -------------------------------------------------------------------------------


def frame_codes(sae: TopKSAE, acts: Activations) -> dict[int, np.ndarray]:
    """episode -> [T, width]: each frame's feature activations, mean over its captured denoising steps."""
    z = codes(sae, acts.x)
    out = {}
    for r in acts.records:
        rows = acts.episode == r.episode
        T = r.num_frames
        out[r.episode] = z[rows].reshape(T, -1, z.shape[1]).mean(1)
    return out


def _pearson(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[W, C] Pearson r between the columns of a [F, W] and b [F, C]; NaN where a column is constant."""
    a, b = a - a.mean(0), b - b.mean(0)
    sa, sb = np.sqrt((a**2).sum(0)), np.sqrt((b**2).sum(0))
    with np.errstate(invalid="ignore", divide="ignore"):
        return (a.T @ b) / np.outer(sa, sb)


def _max_class(r: np.ndarray, names: list) -> list[dict | None]:
    """Per feature the class of largest point-biserial r (None where the feature never varies)."""
    out = []
    for row in r:
        if np.isnan(row).all():
            out.append(None)
        else:
            c = int(np.nanargmax(row))
            out.append({"r": float(row[c]), "class": names[c]})
    return out


def correlations(
    acts: Activations, per_frame: dict[int, np.ndarray], missing: dict[str, str], object_heads: Sequence[int]
) -> dict:
    """Per feature, its point-biserial r with each skill id (max over classes), its Pearson r with the object
    heads' object mass at the SAE's layer (frames with a valid mask) and its r with the task (max over tasks);
    a label the data lack is left out, its sentence under "missing"."""
    records = acts.records
    z = np.concatenate([per_frame[r.episode] for r in records])
    out: dict = {"missing": {}}
    if "skill" in missing or any(r.skill_id is None for r in records):
        out["missing"]["skill"] = missing.get("skill", "no skill ids in this dataset")
    else:
        ids = np.concatenate([r.skill_id for r in records])
        classes = sorted(set(ids.tolist()))
        out["skill"] = _max_class(_pearson(z, (ids[:, None] == np.array(classes)).astype(float)), classes)
    if "object" in missing:
        out["missing"]["object"] = missing["object"]
    else:
        masses, valid = [], []
        for r in records:
            mass, _, ok = frame_masses(r.at("mean"))
            row = r.rows([acts.place.layer])[0]
            masses.append(mass[:, row][:, list(object_heads)].mean(1))
            valid.append(ok)
        m, ok = np.concatenate(masses), np.concatenate(valid)
        if ok.sum() < 3:
            out["missing"]["object"] = "fewer than 3 frames with a labelled object mask"
        else:
            r = _pearson(z[ok], m[ok, None])[:, 0]
            out["object_mass"] = [None if np.isnan(v) else float(v) for v in r]
    tasks = sorted({r.task for r in records})
    if len(tasks) < 2:
        out["missing"]["task"] = f"one task only ({tasks[0]!r}), so no task correlation"
    else:
        t = np.concatenate([np.full(r.num_frames, tasks.index(r.task)) for r in records])
        out["task"] = _max_class(_pearson(z, (t[:, None] == np.arange(len(tasks))).astype(float)), tasks)
    return out


def top_frames(per_frame: dict[int, np.ndarray], feature: int, n: int = 8) -> list[dict]:
    """The n (episode, frame, activation) where `feature` is largest (per-frame mean over steps), largest first."""
    rows = [(e, t, float(v)) for e, z in per_frame.items() for t, v in enumerate(z[:, feature]) if v > 0]
    rows.sort(key=lambda r: -r[2])
    return [{"episode": int(e), "frame": int(t), "activation": v} for e, t, v in rows[:n]]


def episode_activation(sae: TopKSAE, acts: Activations, episode: int, feature: int) -> np.ndarray:
    """[T] feature `feature` over an episode (per frame, mean over its steps and queries): the browser's curve."""
    rows = acts.episode == episode
    if not rows.any():
        raise UserError(
            f"episode {episode} is not among the collected episodes {sorted(set(acts.episode.tolist()))}"
        )
    z = codes(sae, acts.x[rows])[:, feature]
    return z.reshape(int(acts.frame[rows].max()) + 1, -1).mean(1)


# --- the whole analysis, saved -----------------------------------------------------------------------------


def analyse(
    model: Pi0Model,
    frames,
    acts: Activations,
    config: SAEConfig,
    *,
    test_fraction: float = 0.25,
    fm_frames: int = 128,
    top_n: int = 8,
) -> tuple[Trained, dict]:
    """Train on the activations of all but the held-out episodes (`split_by_episode`, whole episodes) and
    report: variance explained (train, held-out), the flow-matching loss with the SAE's reconstruction in place
    of the activation on held-out frames, dead features, and per feature its firing rate, top frames and label
    correlations (JSON-able: the report and the workbench read it as it is)."""
    train, test = split_by_episode(acts.episode, test_fraction, seed=config.seed)
    trained = train_sae(acts.x[train], config)
    sae, place = trained.sae, acts.place
    z = codes(sae, acts.x)
    per_frame = frame_codes(sae, acts)
    N = model.config.expert.num_heads
    object_heads = [h for h, g in enumerate(head_groups(model.guidance, N)) if g == "object"]
    corr = correlations(acts, per_frame, missing_labels(frames.source, frames.cameras), object_heads)
    held_out = sorted(set(acts.episode[test].tolist()))
    fired = z > 0
    features = []
    for f in range(config.width):
        row = {"feature": f, "rate": float(fired[:, f].mean()), "mean": float(z[:, f].mean())}
        row["top_frames"] = top_frames(per_frame, f, top_n)
        for label in ("skill", "object_mass", "task"):
            if label in corr:
                row[label] = corr[label][f]
        features.append(row)
    report = {
        "place": place.name,
        "layer": place.layer,
        "heads": list(place.heads),
        "activation": ACTIVATION[place.kind],
        "dim": acts.dim,
        "config": dataclasses.asdict(config),
        "tokens": {"train": int(train.sum()), "test": int(test.sum())},
        "episodes": {"train": sorted(set(acts.episode[train].tolist())), "test": held_out},
        "train_seconds": trained.seconds,
        "loss_curve": trained.losses,
        "variance_explained": {
            "train": variance_explained(sae, acts.x[train]),
            "test": variance_explained(sae, acts.x[test]),
        },
        "fm_loss": fm_losses(model, frames, held_out, sae, place, seed=config.seed, max_frames=fm_frames),
        "dead": {
            "training": int(trained.dead.sum()),  # no activation over the last dead_tokens training tokens
            "never_fired": int((~fired.any(0)).sum()),  # on every token, train and test
        },
        "l0": float(fired.sum(1).mean()),
        "missing": corr["missing"],
        "features": features,
    }
    return trained, report


def save(folder: str | Path, trained: Trained, place: Place, report: dict) -> Path:
    """sae.safetensors (weights; metadata: the config and place as JSON) and sae.json in `folder`."""
    from safetensors.torch import save_file

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    meta = {
        "config": json.dumps(dataclasses.asdict(trained.config)),
        "place": json.dumps(dataclasses.asdict(place)),
    }
    tensors = {k: v.detach().contiguous() for k, v in trained.sae.state_dict().items()}
    save_file(tensors, folder / SAE_FILE, metadata=meta)
    (folder / REPORT_FILE).write_text(json.dumps(report, indent=1, allow_nan=False))
    return folder


def load(path: str | Path) -> tuple[TopKSAE, Place, SAEConfig]:
    """The SAE saved by `save` (a folder or its sae.safetensors)."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = Path(path)
    path = path / SAE_FILE if path.is_dir() else path
    if not path.is_file():
        raise UserError(f"SAE file {path} does not exist; train one with guidedvla-probe sae")
    with safe_open(str(path), "pt") as f:
        meta = f.metadata()
    tensors = load_file(path)
    config = SAEConfig(**json.loads(meta["config"]))
    p = json.loads(meta["place"])
    sae = TopKSAE(tensors["W_dec"].shape[0], config.width, config.k)
    sae.load_state_dict(tensors)
    return sae.eval(), Place(p["kind"], int(p["layer"]), tuple(p["heads"])), config
