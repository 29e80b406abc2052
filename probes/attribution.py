"""Attribution of a part of the action chunk to the inputs: image patches per camera, instruction tokens, state.

The target is a scalar of the sampled chunk in the model's normalised action space (z-scores, so dims with
different raw units weigh alike), over a horizon range [a, b) and some action dims (`Target`):
  "sum"  (default) the sum of the slice: linear in the chunk, so a positive attribution pushes those actions up
         and the attributions of a slice are the sums of its elements' attributions;
  "l2"   the slice's L2 norm: how much the inputs drive the motion's size whatever its sign (signs of several
         dims would cancel in a sum).

The chunk is a deterministic function of the inputs once the noise is fixed (`probes.extract.batch_noise`, the
extraction's own noise of each frame). Two ways to differentiate it (`mode`):
  "sample" (default) through the whole Euler loop of `sample_actions` (every velocity evaluation, each step's
           K/V of the prefix recomputed from the interpolated inputs): the chunk the robot executes;
  "step"   through one `denoise_step` k (k = 0 is t = 1): the one-step estimate of the clean chunk
           x0 = x_k - t_k v(x_k, t_k), where x_k is the real input's Euler state at step k, held fixed; one
           velocity evaluation per gradient, num_steps times cheaper.
The frozen depth encoder's tokens (GuidedVLA depth heads) are computed once from the frame and held: pixels are
attributed through SigLIP only.

Methods (inputs x, baselines b; the attribution of an input element is (x - b) * its path gradient):
  "ig"       integrated gradients over the straight path b + alpha (x - b), all inputs moving together, with
             Gauss-Legendre quadrature on [0, 1] (`ig_steps` nodes): completeness, sum(attributions) =
             target(x) - target(b), holds to the quadrature's error (reported per frame);
  "gxi"      gradient x (input - baseline) at the input (one gradient; no completeness);
  "rollout"  attention rollout (below); ignores `dims` (attention is per token, not per action dim).
Baselines: images black in the model's range (-1); language the pad token's embedding (id 0) at every position,
the mask unchanged (not the zero vector: the LM's RMSNorm maps alpha * e to e / |e| for any alpha > ~1e-3, a step
at alpha = 0 that no quadrature sees, and completeness failed by 10-15% on the tiny model); state zeros, i.e. the
normalised mean. Pixel attributions are summed over channels
and over each patch of the model's patch grid, so they overlay like attention maps ([V, P], `KeyLayout` order).

Attention rollout (Abnar & Zuidema 2020) on the joint token axis S = [prefix | suffix] of `model.key_layout()`.
pi0's layer l is one joint layer: the prefix tokens attend the prefix keys with the PaliGemma LM's layer l
(`prefix_patterns`, the LM pass of `gemma.lm_prefix_forward` with its probabilities kept), the suffix queries
attend [prefix keys of LM layer l | suffix keys] with the expert's layer l (`Capture(path="attn")`: the pretrained
attention of every layer; a guided layer's factor branch, fused through a zero-initialised projection, is left
out). Per layer the head-averaged joint matrix is

    J_l = [[A_l^LM (P x P), 0], [A_l^expert (Q x S)]]    (the prefix never attends the suffix)
    Â_l = rownorm(0.5 J_l + 0.5 I)                       (residual as identity; rows of padding: identity)
    R   = Â_L ... Â_2 Â_1

and a row of R is the mass of that token's last-layer state on the layer-0 tokens: image patches, language
embeddings, the state token and the noisy action tokens (the step's own input). The target's rows are the action
queries of the horizon range, averaged; "sample" averages the rollout over the Euler steps (each step's velocity
enters the chunk with the same weight dt), "step" takes step k's. Keys that are never attended (padding, a
missing camera) get no mass, and each row sums to 1.

Model-randomisation sanity check (Adebayo et al. 2018): the expert's layers re-initialised (`randomised_expert`);
the Spearman correlation of |patch attributions| of the trained model with the randomised one's, beside a
control of the trained model under other noise (`randomisation_check`). An attribution that looks at the model
gives a lower correlation for the randomised model than the control.

API (plain numpy / JSON-able outputs, for the report and the workbench):
    attribute(model, obs, noise, target, method="ig", ...)        -> FrameAttribution (arrays per frame)
    attribute_frames(model, frames, episode, [t], target, ...)   -> dict (what attribution.json holds)
    randomisation_check(model, obs, noise, target, ...)          -> dict of correlations
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch import nn

from guidedvla.capture import Capture
from guidedvla.data.open import camera_name
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from guidedvla.model.gemma import eager_probs, expand_kv, lm_prefix_forward, rope_tables
from guidedvla.model.pi0 import PrefixCache, prefix_attention_mask
from guidedvla.observation import Observation
from guidedvla.tokenizer import PAD_ID
from probes.extract import batch_noise, collate, frames_processor

Method = Literal["ig", "gxi", "rollout"]
Mode = Literal["sample", "step"]
METHODS: tuple[str, ...] = ("ig", "gxi", "rollout")
MODES: tuple[str, ...] = ("sample", "step")
REDUCES: tuple[str, ...] = ("sum", "l2")
DEFAULT_IG_STEPS = 32
BASELINES = {
    "images": "black (-1 in the model's [-1, 1] range)",
    "language": "the pad token's embedding at every position (the mask unchanged)",
    "state": "zeros (the normalised mean)",
}


# --- the target ------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Target:
    """A scalar of the chunk [B, A, 32] (normalised): `reduce` over horizon steps [start, stop) and `dims`
    (None: every step / every action dim of the dataset)."""

    steps: tuple[int, int] | None = None
    dims: tuple[int, ...] | None = None
    reduce: str = "sum"

    def checked(self, horizon: int, action_dims: int) -> Target:
        """This target with its defaults filled in; UserError for a range or dim outside the chunk."""
        if self.reduce not in REDUCES:
            raise UserError(f"target reduce {self.reduce!r} must be one of {', '.join(REDUCES)}")
        a, b = self.steps if self.steps is not None else (0, horizon)
        if not 0 <= a < b <= horizon:
            raise UserError(
                f"--steps {a}:{b} is not a horizon range A:B with 0 <= A < B <= {horizon} (the model's horizon)"
            )
        dims = tuple(range(action_dims)) if self.dims is None else tuple(int(d) for d in self.dims)
        bad = [d for d in dims if not 0 <= d < action_dims]
        if bad or not dims:
            raise UserError(
                f"--dims {list(dims)} must list action dims in 0..{action_dims - 1} (the dataset's action dims)"
            )
        return Target((a, b), dims, self.reduce)

    def __call__(self, chunk: torch.Tensor) -> torch.Tensor:
        a, b = self.steps
        part = chunk[:, a:b][..., list(self.dims)].float()
        if self.reduce == "sum":
            return part.sum((1, 2))
        return part.pow(2).sum((1, 2)).sqrt()

    def to_json(self) -> dict:
        return {"steps": list(self.steps), "dims": list(self.dims), "reduce": self.reduce}


def parse_steps(text: str | None) -> tuple[int, int] | None:
    """--steps "A:B" -> (A, B) (None: the whole horizon)."""
    if text is None:
        return None
    try:
        a, b = text.split(":")
        return int(a), int(b)
    except ValueError:
        raise UserError(f"--steps {text!r} must be a horizon range A:B such as 0:5") from None


def parse_dims(text: str | None) -> tuple[int, ...] | None:
    """--dims "0,1,2" -> (0, 1, 2) (None: every action dim)."""
    if text is None:
        return None
    try:
        return tuple(int(d) for d in text.split(",") if d.strip())
    except ValueError:
        raise UserError(f"--dims {text!r} must be comma-separated action dims such as 0,1,2") from None


# --- the chunk as a differentiable function of the inputs ------------------------------------------------------


@contextlib.contextmanager
def _language_embeddings(model: Pi0Model, embeddings: torch.Tensor):
    """Within the block, the LM's token embedding returns `embeddings` [B, L, D] (before the sqrt(width) scale)
    in place of the table's rows."""
    table = model.paligemma_with_expert.paligemma.model.language_model.embed_tokens
    handle = table.register_forward_hook(lambda *_: embeddings)
    try:
        yield
    finally:
        handle.remove()


def _prefix(model: Pi0Model, obs: Observation, language: torch.Tensor, depth_kv) -> PrefixCache:
    """`Pi0Model.encode_prefix` with the language embeddings given and the depth K/V held (differentiable)."""
    with _language_embeddings(model, language):
        embs, pad = model.embed_prefix(obs)
    positions = torch.cumsum(pad.long(), dim=1) - 1
    lm = model.paligemma_with_expert.paligemma.model.language_model
    kv = lm_prefix_forward(
        lm, model.config.lm, embs, prefix_attention_mask(pad), positions, eager=model.attn_impl == "eager"
    )
    return PrefixCache(kv=kv, pad=pad, depth_kv=depth_kv)


def _euler(model: Pi0Model, state, cache: PrefixCache, x: torch.Tensor, num_steps: int, stop: int):
    """`sample_actions`' Euler loop for steps 0..stop-1 from x; returns x after them."""
    B, dt = x.shape[0], -1.0 / num_steps
    for k in range(stop):
        time = torch.full((B,), 1.0 + k * dt, dtype=torch.float32, device=x.device)
        v, _ = model.denoise_step(state, cache, x, time)
        x = x + dt * v
    return x


def _repeat(t: torch.Tensor, m: int) -> torch.Tensor:
    return t.repeat(m, *([1] * (t.dim() - 1)))


class ChunkFunction:
    """chunk(images, language embeddings, state) -> the normalised chunk [m*B, A, 32] of a batch of frames for m
    stacked copies of the inputs, with the noise, the depth tokens and (mode "step") x_k held at the frames'."""

    def __init__(
        self, model: Pi0Model, obs: Observation, noise: torch.Tensor, mode: Mode = "sample", step: int = 0
    ):
        if mode not in MODES:
            raise UserError(f"attribution mode {mode!r} must be one of {', '.join(MODES)}")
        self.num_steps = model.config.num_steps
        if not 0 <= step < self.num_steps:
            raise UserError(f"--t-step {step} must be a denoising step 0..{self.num_steps - 1}")
        self.model, self.mode, self.step = model, mode, step
        self.obs = obs.to(model.device)
        self.noise = noise.to(model.device, torch.float32)
        dtype = model.compute_dtype
        self.table = model.paligemma_with_expert.paligemma.model.language_model.embed_tokens
        with torch.no_grad():
            self.inputs = {
                "images": self.obs.images.float(),
                "language": self.table(self.obs.tokens).float(),
                "state": self.obs.state.float(),
            }
            self.depth_kv = model.depth_kv(self.obs)
            self.x_k = None
            if mode == "step":
                cache = self.prefix(self.inputs["images"], self.inputs["language"].to(dtype), 1)
                self.x_k = _euler(model, self.obs.state, cache, self.noise, self.num_steps, step)

    def baselines(self) -> dict[str, torch.Tensor]:
        x = self.inputs
        with torch.no_grad():
            pad = self.table(torch.full_like(self.obs.tokens, PAD_ID)).float()
        return {
            "images": -torch.ones_like(x["images"]),
            "language": pad,
            "state": torch.zeros_like(x["state"]),
        }

    def prefix(self, images: torch.Tensor, language: torch.Tensor, m: int) -> PrefixCache:
        o = self.obs
        obs = Observation(
            images,
            _repeat(o.image_masks, m),
            _repeat(o.tokens, m),
            _repeat(o.token_masks, m),
            _repeat(o.state, m),
        )
        depth = None if self.depth_kv is None else [(_repeat(k, m), _repeat(v, m)) for k, v in self.depth_kv]
        return _prefix(self.model, obs, language, depth)

    def __call__(self, images: torch.Tensor, language: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        model = self.model
        m = images.shape[0] // self.obs.batch_size
        # SigLIP casts the images itself, as in sample_actions; the hooked embeddings meet the LM in its dtype
        cache = self.prefix(images, language.to(model.compute_dtype), m)
        if self.mode == "sample":
            return _euler(model, state, cache, _repeat(self.noise, m), self.num_steps, self.num_steps)
        t = 1.0 + self.step * (-1.0 / self.num_steps)  # sample_actions' t_k
        x = _repeat(self.x_k, m)
        v, _ = model.denoise_step(state, cache, x, torch.full((x.shape[0],), t, device=x.device))
        return x - t * v


# --- gradient methods ------------------------------------------------------------------------------------------


def _nodes(method: str, ig_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Points alpha on the path and their quadrature weights (summing to 1)."""
    if method == "gxi":
        return np.ones(1), np.ones(1)
    if ig_steps < 1:
        raise UserError(f"--ig-steps {ig_steps} must be at least 1")
    x, w = np.polynomial.legendre.leggauss(ig_steps)
    return (x + 1) / 2, w / 2


def gradient_attribution(
    f: ChunkFunction, target: Target, method: str = "ig", ig_steps: int = DEFAULT_IG_STEPS, batch: int = 8
) -> dict[str, torch.Tensor]:
    """Per-element attributions {images [B, V, C, H, W], language [B, L, D], state [B, 32]} and the targets
    f(x), f(b) [B]. `batch`: path points per forward/backward (memory grows with it)."""
    x, b = f.inputs, f.baselines()
    alphas, weights = _nodes(method, ig_steps)
    grads = {k: torch.zeros_like(v) for k, v in x.items()}
    B = f.obs.batch_size
    for lo in range(0, len(alphas), batch):
        a = torch.tensor(alphas[lo : lo + batch], dtype=torch.float32, device=f.model.device)
        w = torch.tensor(weights[lo : lo + batch], dtype=torch.float32, device=f.model.device)
        m = len(a)
        point = {}
        for k in x:
            shape = (m, 1, *([1] * (x[k].dim() - 1)))
            path = b[k][None] + a.view(shape) * (x[k] - b[k])[None]  # [m, B, ...]
            point[k] = path.reshape(m * B, *x[k].shape[1:]).requires_grad_(True)
        with torch.enable_grad():
            value = target(f(point["images"], point["language"], point["state"])).view(m, B)
            # allow_unused: pi0.5 reads the state as language tokens, so the continuous state is no input
            g = torch.autograd.grad((value * w[:, None]).sum(), list(point.values()), allow_unused=True)
        for k, gk in zip(point, g, strict=True):
            if gk is not None:
                grads[k] += gk.view(m, B, *x[k].shape[1:]).sum(0).float()
    with torch.no_grad():
        f_x = target(f(x["images"], x["language"], x["state"]))
        f_b = target(f(b["images"], b["language"], b["state"]))
    return {k: (x[k] - b[k]) * grads[k] for k in x} | {"f_x": f_x, "f_b": f_b}


def to_patches(pixels: torch.Tensor, patch_size: int) -> torch.Tensor:
    """Pixel attributions [B, V, C, H, W] -> per patch [B, V, P] (sum over channels and the patch's pixels,
    raster order as SigLIP's patch tokens)."""
    B, V, _, H, W = pixels.shape
    g_h, g_w = H // patch_size, W // patch_size
    per_pixel = pixels.sum(2).reshape(B, V, g_h, patch_size, g_w, patch_size)
    return per_pixel.sum((3, 5)).reshape(B, V, g_h * g_w)


# --- attention rollout -----------------------------------------------------------------------------------------


@torch.no_grad()
def prefix_patterns(model: Pi0Model, obs: Observation) -> tuple[torch.Tensor, torch.Tensor]:
    """The PaliGemma LM's head-averaged attention over the prefix, [L, B, P, P] float32, and the prefix validity
    [B, P]: `gemma.lm_prefix_forward`'s computation with its probabilities kept."""
    obs = obs.to(model.device)
    embs, pad = model.embed_prefix(obs)
    cfg = model.config.lm
    lm = model.paligemma_with_expert.paligemma.model.language_model
    rope = rope_tables(torch.cumsum(pad.long(), dim=1) - 1, cfg.head_dim, cfg.rope_theta)
    mask, scale, x = prefix_attention_mask(pad), cfg.head_dim**-0.5, embs
    patterns = []
    for layer in lm.layers:
        q, k, v, _ = layer.self_attn.qkv(layer.input_layernorm(x), rope)
        probs = eager_probs(q, k, mask, scale)
        patterns.append(probs.float().mean(1))
        x = x + layer.self_attn.out(torch.matmul(probs, expand_kv(v, q.shape[1])))
        x = x + layer.mlp(layer.post_attention_layernorm(x))
    return torch.stack(patterns), pad


def rollout_matrix(prefix: torch.Tensor, suffix: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """R [B, S, S] from head-averaged prefix patterns [L, B, P, P], suffix patterns [L, B, Q, S] and key
    validity [B, S] (module docstring)."""
    L, B, P, _ = prefix.shape
    S = suffix.shape[-1]
    eye = torch.eye(S, device=suffix.device).expand(B, S, S)
    R = eye
    for layer in range(L):
        joint = torch.zeros(B, S, S, device=suffix.device)
        joint[:, :P, :P] = prefix[layer]
        joint[:, P:] = suffix[layer]
        a = 0.5 * joint + 0.5 * eye
        a = torch.where(
            valid[:, :, None], a, eye
        )  # a padding query's row (never reached) is its own identity
        R = (a / a.sum(-1, keepdim=True)) @ R
    return R


def attention_rollout(f: ChunkFunction, target: Target) -> torch.Tensor:
    """[B, S] rollout mass of the target's action queries over the joint keys (rows sum to 1)."""
    model, layout = f.model, f.model.key_layout()
    if model.config.lm.depth != model.config.expert.depth:
        raise UserError("attention rollout needs as many LM layers as expert layers (pi0's joint layers)")
    steps = "all" if f.mode == "sample" else [f.step]
    capture = Capture(
        layers=range(model.config.expert.depth),
        heads="all",
        path="attn",
        depth_patterns=False,
        skill=False,
        steps=steps,
    )
    _, trace = model.sample_actions(f.obs, noise=f.noise, capture=capture)
    prefix, pad = prefix_patterns(model, f.obs)
    valid = torch.cat(
        [pad, torch.ones(pad.shape[0], layout.suffix_len, dtype=torch.bool, device=pad.device)], 1
    )
    a, b = target.steps
    rows = [layout.actions.start + j for j in range(a, b)]
    mass = []
    for record in trace.steps:
        suffix = record.stack("pattern", path="attn")[0].to(prefix.device).mean(2)  # [L, B, Q, S]
        mass.append(rollout_matrix(prefix, suffix, valid)[:, rows].mean(1))
    return torch.stack(mass).mean(0)


# --- one call for every method ---------------------------------------------------------------------------------


@dataclasses.dataclass
class FrameAttribution:
    """Attributions of a batch of frames (numpy): patches [B, V, P], language [B, L], state [B] (None without a
    state token), actions [B, A] (rollout: mass on the noisy action tokens), totals per token type, and for the
    gradient methods target(x), target(baseline) [B] and the completeness error |sum - (f_x - f_b)| / |f_x - f_b|."""

    method: str
    patches: np.ndarray
    language: np.ndarray
    state: np.ndarray | None
    actions: np.ndarray | None = None
    f_x: np.ndarray | None = None
    f_b: np.ndarray | None = None

    def totals(self, cameras: Sequence[str | None]) -> list[dict[str, float]]:
        """Per frame the total per token type: image per camera (slots without a camera, None, left out),
        language, state, actions (rollout)."""
        out = []
        for i in range(self.patches.shape[0]):
            row = {
                f"image/{c}": float(self.patches[i, v].sum()) for v, c in enumerate(cameras) if c is not None
            }
            row["language"] = float(self.language[i].sum())
            if self.state is not None:
                row["state"] = float(self.state[i])
            if self.actions is not None:
                row["actions"] = float(self.actions[i].sum())
            out.append(row)
        return out

    @property
    def total(self) -> np.ndarray:
        parts = [self.patches.sum((1, 2)), self.language.sum(1)]
        parts += [self.state] if self.state is not None else []
        parts += [self.actions.sum(1)] if self.actions is not None else []
        return np.sum(parts, 0)

    @property
    def completeness_error(self) -> np.ndarray | None:
        if self.f_x is None:
            return None
        gap = self.f_x - self.f_b
        return np.abs(self.total - gap) / np.maximum(np.abs(gap), 1e-12)


def attribute(
    model: Pi0Model,
    obs: Observation,
    noise: torch.Tensor,
    target: Target,
    method: Method = "ig",
    *,
    ig_steps: int = DEFAULT_IG_STEPS,
    mode: Mode = "sample",
    step: int = 0,
    batch: int = 8,
) -> FrameAttribution:
    """Attribution of `target` of the chunk sampled from `obs` with `noise` [B, A, 32] (module docstring). The
    target must be `Target.checked`."""
    if method not in METHODS:
        raise UserError(f"--method {method!r} must be one of {', '.join(METHODS)}")
    f = ChunkFunction(model, obs, noise, mode, step)
    layout = model.key_layout()
    B = obs.batch_size
    if method == "rollout":
        mass = attention_rollout(f, target).cpu().numpy()
        return FrameAttribution(
            method,
            patches=mass[:, layout.images].reshape(B, layout.num_cameras, layout.tokens_per_view),
            language=mass[:, layout.language],
            state=mass[:, layout.state] if layout.state_token else None,
            actions=mass[:, layout.actions],
        )
    out = {k: v.detach().cpu() for k, v in gradient_attribution(f, target, method, ig_steps, batch).items()}
    return FrameAttribution(
        method,
        patches=to_patches(out["images"], model.config.vision.patch_size).numpy(),
        language=out["language"].sum(-1).numpy(),
        state=out["state"].sum(-1).numpy() if layout.state_token else None,
        f_x=out["f_x"].numpy(),
        f_b=out["f_b"].numpy(),
    )


# --- model-randomisation sanity check --------------------------------------------------------------------------


def randomised_expert(model: Pi0Model, seed: int = 0) -> Pi0Model:
    """A copy of `model` whose action-expert layers' linear maps are re-initialised (PyTorch's default init,
    seeded): the cascading-randomisation endpoint of Adebayo et al. for the action path."""
    copied = copy.deepcopy(model)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for module in copied.expert_layers.modules():
            if isinstance(module, nn.Linear):
                module.reset_parameters()
    return copied


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def patch_correlation(x: FrameAttribution, y: FrameAttribution, image_masks: np.ndarray) -> float:
    """Mean over frames of the Spearman correlation of |patch attributions| over the frame's present cameras."""
    rhos = [
        spearman(np.abs(x.patches[i][image_masks[i]]).ravel(), np.abs(y.patches[i][image_masks[i]]).ravel())
        for i in range(x.patches.shape[0])
    ]
    return float(np.mean(rhos))


def randomisation_check(
    model: Pi0Model,
    obs: Observation,
    noise: torch.Tensor,
    target: Target,
    method: Method = "ig",
    *,
    control_noise: torch.Tensor | None = None,
    seed: int = 0,
    reference: FrameAttribution | None = None,
    **kwargs,
) -> dict[str, float]:
    """{"random": rho(trained, randomised expert), "control": rho(trained, trained under `control_noise`)}:
    Spearman correlations of |patch attributions| (`patch_correlation`); `reference` reuses the trained
    model's attribution under `noise`. A sound attribution gives random < control."""
    trained = reference or attribute(model, obs, noise, target, method, **kwargs)
    if control_noise is None:
        control_noise = torch.randn(noise.shape, generator=torch.Generator().manual_seed(seed + 1))
    control = attribute(model, obs, control_noise, target, method, **kwargs)
    random = attribute(randomised_expert(model, seed), obs, noise, target, method, **kwargs)
    masks = obs.image_masks.cpu().numpy()
    return {
        "random": patch_correlation(trained, random, masks),
        "control": patch_correlation(trained, control, masks),
    }


# --- frames of a dataset -----------------------------------------------------------------------------------------


def token_texts(tokenizer, ids: Sequence[int]) -> list[str]:
    """What each token id reads as (a word, a SentencePiece piece), for the token strip."""
    vocab = getattr(tokenizer, "vocab", None)
    if vocab is not None:
        return [vocab[i] if 0 <= i < len(vocab) else f"#{i}" for i in ids]
    import sentencepiece

    sp = sentencepiece.SentencePieceProcessor(model_proto=tokenizer.proto)
    return [sp.id_to_piece(int(i)) for i in ids]


def frame_observation(frames, episode: int, frame_indices: Sequence[int]) -> Observation:
    """The model inputs of some frames of an episode; UserError for a frame out of range."""
    items = frames.episode_items(episode)
    T = items.stop - items.start
    bad = [t for t in frame_indices if not 0 <= int(t) < T]
    if bad:
        raise UserError(f"--frame {bad[0]} is out of range: episode {episode} has frames 0..{T - 1}")
    return collate(frames, [items.start + int(t) for t in frame_indices]).observation


def attribute_frames(
    model: Pi0Model,
    frames,
    episode: int,
    frame_indices: Sequence[int],
    target: Target,
    method: Method = "ig",
    *,
    ig_steps: int = DEFAULT_IG_STEPS,
    mode: Mode = "sample",
    step: int = 0,
    seed: int = 0,
    sanity: bool = False,
) -> dict:
    """Attribution of some frames of an episode of `frames` (`probes.extract.open_frames`), each with its
    extraction noise (seed, episode, frame): the JSON-able dict `attribution.json` holds. `sanity` adds the
    model-randomisation check."""
    processor = frames_processor(frames)
    action_dims = processor.action_out_dims or processor.action_norm.size
    target = target.checked(model.config.action_horizon, action_dims)
    obs = frame_observation(frames, episode, frame_indices)
    noise = batch_noise(model, seed, episode, frame_indices)
    kwargs = {"ig_steps": ig_steps, "mode": mode, "step": step}
    result = attribute(model, obs, noise, target, method, **kwargs)
    cameras = [camera_name(c) if c is not None else None for c in frames.cameras]
    totals = result.totals(cameras)
    out_frames = []
    for i, t in enumerate(frame_indices):
        n_tok = int(obs.token_masks[i].sum())
        row = {
            "frame": int(t),
            "cameras": {
                c: result.patches[i, v].tolist() for v, c in enumerate(cameras) if obs.image_masks[i, v]
            },
            "tokens": token_texts(processor.tokenizer, obs.tokens[i, :n_tok].tolist()),
            "language": result.language[i, :n_tok].tolist(),
            "state": None if result.state is None else float(result.state[i]),
            "totals": totals[i],
        }
        if result.actions is not None:
            row["actions"] = result.actions[i].tolist()
        if result.f_x is not None:
            row |= {
                "target": float(result.f_x[i]),
                "baseline_target": float(result.f_b[i]),
                "attribution_sum": float(result.total[i]),
                "completeness_error": float(result.completeness_error[i]),
            }
        out_frames.append(row)
    out = {
        "method": method,
        "episode": int(episode),
        "target": target.to_json(),
        "mode": mode,
        "step": step if mode == "step" else None,
        "seed": seed,
        "patch_grid": model.config.vision.image_size // model.config.vision.patch_size,
        "frames": out_frames,
    }
    if method == "ig":
        out["ig_steps"] = ig_steps
    if method != "rollout":
        out["baselines"] = BASELINES
    if sanity:
        out["randomisation"] = randomisation_check(
            model, obs, noise, target, method, seed=seed, reference=result, **kwargs
        )
    return out


# --- figures -----------------------------------------------------------------------------------------------------


def write_outputs(result: dict, images: torch.Tensor, out: Path) -> list[Path]:
    """attribution.json (`result` of `attribute_frames`), an overlay PNG per camera and a token strip PNG per
    frame over the frames' model images [B, V, C, H, W] in `out`."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sessions import atomic_write_json

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "attribution.json", result)
    signed = result["method"] != "rollout"
    cmap = "RdBu_r" if signed else "inferno"
    g = result["patch_grid"]
    written = [out / "attribution.json"]
    for i, row in enumerate(result["frames"]):
        t = row["frame"]
        for v, (camera, patches) in enumerate(row["cameras"].items()):
            heat = np.asarray(patches, np.float32).reshape(g, g)
            lim = float(np.abs(heat).max()) or 1.0
            rgb = ((images[i, v].permute(1, 2, 0).float().cpu().numpy() + 1) / 2).clip(0, 1)
            fig, ax = plt.subplots(figsize=(3, 3))
            ax.imshow(rgb, extent=(0, g, g, 0))
            im = ax.imshow(
                heat,
                cmap=cmap,
                alpha=0.55,
                extent=(0, g, g, 0),
                interpolation="nearest",
                vmin=-lim if signed else 0,
                vmax=lim,
            )
            fig.colorbar(im, ax=ax, fraction=0.046)
            ax.set_title(f"{camera} frame {t} ({result['method']})", fontsize=8)
            ax.axis("off")
            path = out / f"overlay_{camera}_frame{t}.png"
            fig.savefig(path, dpi=90, bbox_inches="tight")
            plt.close(fig)
            written.append(path)
        labels = [*row["tokens"], *(["state"] if row["state"] is not None else [])]
        values = np.asarray([*row["language"], *([row["state"]] if row["state"] is not None else [])])
        lim = float(np.abs(values).max()) or 1.0
        fig, ax = plt.subplots(figsize=(max(3, 0.6 * len(labels)), 1.2))
        ax.imshow(values[None], cmap=cmap, vmin=-lim if signed else 0, vmax=lim, aspect="auto")
        ax.set_xticks(range(len(labels)), [json.dumps(s)[1:-1] for s in labels], rotation=60, fontsize=7)
        ax.set_yticks([])
        ax.set_title(f"tokens frame {t} ({result['method']})", fontsize=8)
        path = out / f"tokens_frame{t}.png"
        fig.savefig(path, dpi=90, bbox_inches="tight")
        plt.close(fig)
        written.append(path)
    return written
