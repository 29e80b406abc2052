"""Training recipe: the paper's two stages, scaled to a CPU.

  stage 1  plain flow-matching training of pi0 (here from scratch: no pretrained tiny pi0 exists);
  stage 2  continue from stage 1 with guidance (lambda_obj = lambda_skill = 0.001 by default) for each variant:
           pi0 (no guidance, same budget), object, skill, depth, all (GuidedVLA), mixture.

Prefix features: stage 1 trains the whole model end to end, which is what gives the vision + language stream
useful features for a tiny model; stage 2 freezes that prefix (vision tower, projector, PaliGemma LM) and trains
the action expert with its guided heads, as the paper places every guided head in the action expert. With the
prefix frozen no gradient flows into it, which cuts a stage-2 step to a fraction of a stage-1 step.

Deterministic for a seed: the batch of step s and its noise/time depend only on (seed, stage, s), so a resumed
run reproduces an uninterrupted one. Checkpoints carry the optimizer state; `model.safetensors` of a stage is
written when the stage ends, and a finished stage is never retrained.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from guidedvla.atomic import atomic_write_json, save_tensors
from guidedvla.checkpoint import load_checkpoint, read_safetensors, save_checkpoint
from guidedvla.config import OFFICIAL_GUIDANCE, GuidanceConfig, preset
from guidedvla.demo import resolve
from guidedvla.devices import model_device, place_model
from guidedvla.errors import UserError
from guidedvla.losses import LossTerms, training_loss
from guidedvla.model import Pi0Model
from guidedvla.model.depth import TinyDepthNet

VARIANTS = ("pi0", "object", "skill", "depth", "all", "mixture")
SEMANTICS = ("project", "official")
# the released config's semantics and defaults (config.OFFICIAL_GUIDANCE) that apply at any model size; its
# guided layers (9..12 of 18) and its DA3 depth path (pretrained weights that cannot be fetched here) do not:
# the guided layers stay the third quartile of the expert and depth comes from --depth-encoder
OFFICIAL_SEMANTICS = {
    name: getattr(OFFICIAL_GUIDANCE, name)
    for name in (
        "object_reads", "skill_reads", "control_layers", "branch_init", "fusion", "headwise_gate",
        "object_heads", "depth_heads", "skill_heads", "object_weight", "skill_weight", "object_loss",
    )
}
# TrainConfig's numbers by what they may be: counts of at least 1, amounts of at least 0, finite rates >= 0
_COUNTS = ("batch_size", "val_every", "val_batches", "ckpt_every", "log_every")
_AMOUNTS = ("stage1_steps", "stage2_steps", "warmup_steps", "augment_shift", "seed", "threads")
_RATES = ("lr", "stage2_lr", "weight_decay", "grad_clip", "stage1_ema", "branch_lr_scale")
_OPTIONAL = ("sample_seed", "skill_num_classes")  # None, or a whole number


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    model: str = "tiny"
    variant: str = "all"  # stage-2 guidance variant
    # "project": every factor on the branch of the guided layers (this project's variants); "official": the
    # public GuidedVLA code's semantics (`OFFICIAL_SEMANTICS`: object and skill losses on the origin heads, a
    # branch in every expert layer, random branch init, depth through the branch)
    semantics: str = "project"
    guidance: dict[str, Any] = dataclasses.field(default_factory=dict)  # GuidanceConfig overrides (win)
    stage1_steps: int = 3000
    stage2_steps: int = 1500
    batch_size: int = 16
    lr: float = 5e-4
    stage2_lr: float = 2e-4
    # stage 2: the guided modules (factor branch, fusion, skill classifier, depth projections) learn at
    # stage2_lr times this, the rest of the expert at stage2_lr
    branch_lr_scale: float = 1.0
    warmup_steps: int = 200
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    bf16: bool = False  # mixed precision (autocast); the paper found pure bf16 training broke pi0
    augment_shift: int = 0  # stage 1 only: random shifts of up to this many pixels per view (random_shift)
    freeze_prefix_stage2: bool = True
    val_every: int = 250
    val_batches: int = 4
    ckpt_every: int = 250
    log_every: int = 25
    seed: int = 0
    skill_num_classes: int | None = None  # default: the suite's skill vocabulary
    depth_encoder: str | None = None  # frozen depth encoder (.safetensors from `guidedvla train-depth`)
    # the PaliGemma SentencePiece tokenizer of an imported --init / stage1_init checkpoint (default: beside it)
    tokenizer: str | None = None
    # which dataset camera fills which model camera slot (`--cameras front=KEY,...`); None: inferred from the names
    cameras: str | None = None
    # stage 1 starts from this checkpoint's weights (fresh optimizer, warmup and cosine), e.g. to continue a
    # stage 1 on a grown dataset; None: from the preset's random init
    stage1_init: str | None = None
    # stage 1 only: the weights it saves are an exponential moving average of the trained ones, with this decay
    # (Polyak averaging; openpi trains pi0 with EMA); 0 saves the last step's weights
    stage1_ema: float = 0.0
    # batches, noise and flow time of every step draw from this seed (None: `seed`); `seed` alone fixes the
    # train/validation split. A stage 1 continued on the same data needs a new one, or it replays its parent's
    # batches.
    sample_seed: int | None = None
    threads: int = 0

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise UserError(f"unknown variant {self.variant!r}; choose one of {', '.join(VARIANTS)}")
        if self.semantics not in SEMANTICS:
            raise UserError(f"unknown semantics {self.semantics!r}; choose one of {', '.join(SEMANTICS)}")
        # a config file is input like the command line: a zero batch or a NaN learning rate is refused here,
        # not found as a crash or a diverged run hours later
        for names, least, optional in ((_COUNTS, 1, False), (_AMOUNTS, 0, False), (_OPTIONAL, 0, True)):
            for name in names:
                value = getattr(self, name)
                if optional and value is None:
                    continue
                if not isinstance(value, int) or isinstance(value, bool) or value < least:
                    raise UserError(
                        f"{name}={value!r} in the training config must be a whole number >= {least}"
                    )
        for name in _RATES:
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
                raise UserError(f"{name}={value!r} in the training config must be a finite number >= 0")
        if not 0.0 <= self.stage1_ema < 1.0:
            raise UserError(f"stage1_ema={self.stage1_ema} must be in [0, 1); 0 turns the moving average off")

    @property
    def step_seed(self) -> int:
        return self.seed if self.sample_seed is None else self.sample_seed

    def guidance_config(self, skill_classes: int) -> GuidanceConfig:
        if self.semantics == "official" and self.variant == "mixture":
            raise UserError(
                "the mixture control puts every factor on the branch; it has no official semantics (use "
                "--semantics project)"
            )
        if self.guidance.get("depth_source", "tiny") != "tiny":
            raise UserError(
                "training here reads its depth from --depth-encoder (depth_source 'tiny'): Depth Anything 3 "
                "needs pretrained weights, which only an official checkpoint brings"
            )
        base = OFFICIAL_SEMANTICS if self.semantics == "official" else {}
        try:
            return GuidanceConfig(
                variant=self.variant, skill_num_classes=skill_classes, **(base | self.guidance)
            )
        except (TypeError, ValueError) as err:
            raise UserError(f"bad guidance override in the training config: {err}") from None


PRESETS: dict[str, TrainConfig] = {
    # seconds: a pipeline check
    "smoke": TrainConfig(
        stage1_steps=4,
        stage2_steps=4,
        batch_size=4,
        warmup_steps=2,
        val_every=4,
        val_batches=1,
        ckpt_every=2,
        log_every=1,
    ),
    # the demo recipe (docs/results.md): stage 1 once (with 4-pixel shift augmentation), then stage 2 per variant
    "demo": TrainConfig(stage1_steps=10000, stage2_steps=500, augment_shift=4, val_every=500, ckpt_every=500),
}


def load_train_config(spec: str, **overrides) -> TrainConfig:
    """A preset name or a JSON file with TrainConfig fields; `overrides` (not None) win."""
    if spec in PRESETS:
        base = dataclasses.asdict(PRESETS[spec])
    else:
        path = Path(spec)
        if not path.exists():
            raise UserError(
                f"--config {spec} is neither a preset ({', '.join(PRESETS)}) nor an existing file"
            )
        try:
            base = {**dataclasses.asdict(TrainConfig()), **json.loads(path.read_text())}
        except json.JSONDecodeError as err:
            raise UserError(f"--config {path} is not valid JSON: {err}") from None
    base.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return TrainConfig(**base)
    except TypeError as err:
        raise UserError(f"--config {spec}: {err}") from None


# --- data ----------------------------------------------------------------------------------------------------


def random_shift(images: torch.Tensor, pad: int, rng: np.random.Generator) -> torch.Tensor:
    """Shift augmentation for pixel policies (as in DrQ and Diffusion Policy's random crop): every view of every
    sample is edge-padded by `pad` pixels and cropped back to its size at a random offset. images: [B,V,C,S,S]."""
    B, V, C, H, W = images.shape
    padded = torch.nn.functional.pad(images.reshape(B * V, C, H, W), (pad,) * 4, mode="replicate")
    offsets = rng.integers(0, 2 * pad + 1, size=(B * V, 2))
    crops = [padded[i, :, y : y + H, x : x + W] for i, (y, x) in enumerate(offsets.tolist())]
    return torch.stack(crops).reshape(B, V, C, H, W)


class Batches:
    """Seeded batches over a FrameDataset split: the batch of step s is a pure function of (seed, stage, s).

    With `shift` > 0 the images are randomly shifted (random_shift). Only for plain flow matching: the object
    targets are patch maps of the unshifted frame, so guided stages train on unshifted images."""

    def __init__(self, dataset, items: np.ndarray, collate, batch_size: int, seed: int, shift: int = 0):
        self.dataset, self.items, self.collate = dataset, items, collate
        self.batch_size, self.seed, self.shift = batch_size, seed, shift

    def __call__(self, stage: int, step: int):
        rng = np.random.default_rng((self.seed, stage, step))
        idx = rng.choice(self.items, size=self.batch_size, replace=len(self.items) < self.batch_size)
        batch = self.collate([self.dataset[int(i)] for i in idx])
        if self.shift:
            images = random_shift(batch.observation.images, self.shift, rng)
            batch = dataclasses.replace(
                batch, observation=dataclasses.replace(batch.observation, images=images)
            )
        return batch


def open_data(
    data, model_cfg, skill_classes: int, seed: int, extras: dict | None = None, cameras: str | None = None
):
    """The training data through the processor the checkpoint will carry (`processor_for` with no saved one:
    the dataset's cameras in slot order and stats, the word tokenizer over its tasks or the `tokenizer` extra
    of an imported model; for pi0.5 quantile norms and the state in the prompt): frames, train / validation
    items, the processor, its collate, the split."""
    from guidedvla.data.batches import Collate, FrameDataset, split_episodes
    from guidedvla.data.open import open_dataset
    from guidedvla.processor import processor_for

    source = open_dataset(data, cameras, cache_episodes=1)
    processor = processor_for(model_cfg, extras or {}, source)
    # the policy never reads the depth column (the depth heads read the frozen encoder's features of the RGB)
    frames = FrameDataset.for_model(
        source, model_cfg, processor=processor, num_skills=skill_classes, cache_episodes=10**6, depth=False
    )
    train_eps, val_eps = split_episodes(frames.source.num_episodes, 0.07, seed)
    items = {e: np.array(frames.episode_items(e)) for e in frames.episodes}
    train_items = np.concatenate([items[e] for e in train_eps])
    val_items = np.concatenate([items[e] for e in val_eps]) if val_eps else train_items[:0]
    collate = Collate(processor.tokenizer, processor.max_token_len)
    return frames, train_items, val_items, processor, collate, (train_eps, val_eps)


# --- optimisation ----------------------------------------------------------------------------------------------


def lr_at(step: int, total: int, peak: float, warmup: int) -> float:
    """Linear warmup then cosine decay to 10% of the peak."""
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return peak * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


# the parameters GuidedVLA adds to pi0 (what `branch_lr_scale` applies to)
GUIDED_MODULES = ("object_branch", "zero_conv", "fusion_gate", "skill_head", "depth_branch", "depth_token_proj")


def _optimizer(model: Pi0Model, lr: float, weight_decay: float, branch_lr_scale: float = 1.0):
    """AdamW with decay / no-decay groups, each split into the guided modules (their `lr_scale` is
    `branch_lr_scale`) and the rest (1); the schedule sets each group's lr to the step's rate times its scale."""
    groups: dict[tuple[bool, bool], list] = {}
    for name, p in model.named_parameters():
        if p.requires_grad:
            guided = any(part in GUIDED_MODULES for part in name.split("."))
            groups.setdefault((p.ndim < 2 or "norm" in name, guided), []).append(p)
    return torch.optim.AdamW(
        [
            {
                "params": params,
                "weight_decay": 0.0 if no_decay else weight_decay,
                "lr_scale": branch_lr_scale if guided else 1.0,
            }
            for (no_decay, guided), params in sorted(groups.items())
        ],
        lr=lr,
    )


class Ema:
    """Exponential moving average of a model's trainable weights. The decay ramps up as min(decay,
    (1 + s) / (10 + s)) over the stage's steps s, so the first steps' weights do not linger in the average."""

    def __init__(self, model: Pi0Model, decay: float):
        self.decay = decay
        self.shadow = {n: p.detach().clone() for n, p in model.named_parameters() if p.requires_grad}

    @torch.no_grad()
    def update(self, model: Pi0Model, step: int) -> None:
        keep = min(self.decay, (1 + step) / (10 + step))
        for name, p in model.named_parameters():
            if name in self.shadow:
                self.shadow[name].lerp_(p.detach(), 1.0 - keep)

    @torch.no_grad()
    def swap(self, model: Pi0Model) -> None:
        """Exchange the model's weights with the average (twice restores them)."""
        for name, p in model.named_parameters():
            if name in self.shadow:
                held = p.detach().clone()
                p.copy_(self.shadow[name])
                self.shadow[name] = held


def save_state(
    path: Path, model: Pi0Model, opt: torch.optim.Optimizer, step: int, extra: dict, ema: Ema | None = None
) -> None:
    """Model weights + AdamW state (flattened to tensors) + EMA weights + step, one safetensors file,
    atomically."""
    tensors = {f"model.{k}": v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    if ema is not None:
        tensors.update({f"ema.{k}": v.detach().clone().contiguous() for k, v in ema.shadow.items()})
    for idx, st in opt.state_dict()["state"].items():
        for name, value in st.items():
            tensors[f"opt.{idx}.{name}"] = torch.as_tensor(value).detach().clone().contiguous()
    meta = {"step": str(step), "param_groups": json.dumps(opt.state_dict()["param_groups"]), **extra}
    save_tensors(path, tensors, meta)


def load_state(path: Path, model: Pi0Model, opt: torch.optim.Optimizer, ema: Ema | None = None) -> int:
    """Restore what `save_state` wrote; returns its step. A file that does not fit (truncated, corrupt, or
    written for another model, optimizer or stage1_ema) is a UserError naming it."""
    tensors, meta = read_safetensors(path, "training state")
    unfit = UserError(
        f"training state {path} does not fit this run's model and optimizer (corrupt, or written by another "
        "configuration); delete it to start the stage over"
    )
    params = [p for group in opt.param_groups for p in group["params"]]
    try:
        model.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")}, strict=False)
        saved = {k[4:]: v for k, v in tensors.items() if k.startswith("ema.")}
        if set(saved) != (set(ema.shadow) if ema is not None else set()):
            raise unfit
        state: dict[int, dict] = {}
        for k, v in tensors.items():
            if k.startswith("opt."):
                _, idx, name = k.split(".", 2)
                state.setdefault(int(idx), {})[name] = v
        # AdamW's moments have their parameter's shape; torch itself would only notice at the first step
        if any(v.ndim and v.shape != params[i].shape for i, st in state.items() for v in st.values()):
            raise unfit
        scales = [g["lr_scale"] for g in opt.param_groups]  # a file from before lr_scale lacks them
        opt.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
        for group, scale in zip(opt.param_groups, scales, strict=True):
            group["lr_scale"] = scale
        step = int(meta["step"])
    except (KeyError, ValueError, IndexError, RuntimeError):
        raise unfit from None
    if ema is not None:
        ema.shadow = saved
    return step


class JsonlLog:
    def __init__(self, path: Path):
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path

    def write(self, record: dict) -> None:
        # An append, not an atomic rewrite: the log is a record of progress (nothing reads it to resume), a
        # crash can cut at most its last line, and rewriting it whole at every step would grow with the run.
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()


def _loss(model, batch, action_dims: int, guided: bool, bf16: bool) -> LossTerms:
    """The loss of `batch` on the model's device; bf16: autocast over float32 master weights."""
    batch = batch.to(model.device)
    with torch.autocast(model.device.type, dtype=torch.bfloat16, enabled=bf16):
        return training_loss(
            model,
            batch.observation,
            batch.actions,
            batch.targets if guided else None,
            action_dims=action_dims,
            action_is_pad=batch.action_is_pad,
        )


@torch.no_grad()
def validate(model, batches: Batches | None, n: int, action_dims: int, guided: bool, stage: int) -> dict:
    """Open-loop validation on fixed val batches: flow-matching loss, object mass in mask, skill soft accuracy."""
    if batches is None or len(batches.items) == 0:
        return {}
    model.eval()
    sums: dict[str, list[float]] = {}
    for i in range(n):
        torch.manual_seed(10_000 + i)
        terms = _loss(model, batches(stage + 100, i), action_dims, guided, False)
        for k, v in terms.scalars().items():
            sums.setdefault(k, []).append(v)
    model.train()
    return {f"val_{k}": float(np.mean(v)) for k, v in sums.items()}


def run_stage(
    model: Pi0Model,
    stage: int,
    steps: int,
    peak_lr: float,
    cfg: TrainConfig,
    train: Batches,
    val: Batches | None,
    action_dims: int,
    out: Path,
    log: JsonlLog,
    progress: bool = True,
) -> Pi0Model:
    """Train `model` for `steps` steps, resuming from `out/state.safetensors` when present."""
    guided = model.guidance.enabled
    opt = _optimizer(model, peak_lr, cfg.weight_decay, cfg.branch_lr_scale if stage == 2 else 1.0)
    ema = Ema(model, cfg.stage1_ema) if stage == 1 and cfg.stage1_ema > 0 else None
    state_path = out / "state.safetensors"
    start = load_state(state_path, model, opt, ema) if state_path.exists() else 0
    model.train()
    bar = tqdm(
        range(start, steps),
        initial=start,
        total=steps,
        desc=f"stage {stage}",
        disable=not progress,
        dynamic_ncols=True,
    )
    t_data = t_step = 0.0
    for step in bar:
        t0 = time.perf_counter()
        batch = train(stage, step)
        t1 = time.perf_counter()
        torch.manual_seed(hash((cfg.step_seed, stage, step)) % 2**31)  # noise and time of this step
        for group in opt.param_groups:
            group["lr"] = lr_at(step, steps, peak_lr, cfg.warmup_steps) * group["lr_scale"]
        terms = _loss(model, batch, action_dims, guided, cfg.bf16)
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(
            [p for g in opt.param_groups for p in g["params"]], cfg.grad_clip
        )
        opt.step()
        if ema is not None:
            ema.update(model, step)
        t_data += t1 - t0
        t_step += time.perf_counter() - t1
        done = step + 1
        if done % cfg.log_every == 0 or done == steps:
            record = {
                "stage": stage,
                "step": done,
                "lr": opt.param_groups[0]["lr"],
                "grad_norm": float(grad_norm),
                **terms.scalars(),
                "s_data": t_data,
                "s_compute": t_step,
            }
            t_data = t_step = 0.0
            if done % cfg.val_every == 0 or done == steps:  # of the weights the stage saves
                if ema is not None:
                    ema.swap(model)
                record.update(validate(model, val, cfg.val_batches, action_dims, guided, stage))
                if ema is not None:
                    ema.swap(model)
            log.write(record)
            bar.set_postfix(loss=f"{record['fm']:.4f}")
        if done % cfg.ckpt_every == 0 and done < steps:
            save_state(state_path, model, opt, done, {"config": json.dumps(dataclasses.asdict(cfg))}, ema)
    if ema is not None:
        ema.swap(model)  # the stage's result is the average
    return model.eval()


def _freeze_prefix(model: Pi0Model) -> None:
    model.paligemma_with_expert.paligemma.requires_grad_(False)


def load_depth_encoder(path: str | Path) -> TinyDepthNet:
    """The frozen encoder `train_depth_encoder` wrote (`demo:depth`: the shipped one); UserError naming the
    file when it is missing, corrupt, or holds other weights."""
    path = resolve(path)
    if not path.exists():
        raise UserError(f"depth encoder {path} does not exist; train one with `guidedvla train-depth`")
    state, meta = read_safetensors(path, "depth encoder")
    try:
        encoder = TinyDepthNet(int(meta.get("feature_dim", 64)), float(meta.get("max_depth", 4.0)))
        encoder.load_state_dict(state)
    except (ValueError, RuntimeError):
        raise UserError(
            f"depth encoder {path} does not hold a TinyDepthNet's weights (other tensor names or shapes); "
            "pass a file written by `guidedvla train-depth`"
        ) from None
    return encoder.eval()


def _plain_checkpoint(path: str | Path, flag: str, tokenizer: str | None = None) -> tuple[Pi0Model, dict]:
    """The plain pi0 model a run starts from (`--init` for stage 2, `--stage1-init` for stage 1) and the
    tokenizer extra an imported checkpoint brings (its PaliGemma tokenizer: `tokenizer` or beside it)."""
    path = resolve(path)
    if not path.exists():
        raise UserError(f"{flag} {path} does not exist; pass a model written by `guidedvla train`.")
    model, extras = load_checkpoint(path, tokenizer)
    if model.guidance.enabled:
        raise UserError(
            f"{flag} {path} is a guided ({model.guidance.variant}) model; start from a plain pi0 checkpoint, "
            "such as a run's stage1/model.safetensors."
        )
    return model, kept_tokenizer(extras)


def kept_tokenizer(extras: dict[str, str]) -> dict[str, str]:
    """What a run keeps of the checkpoint it starts from: its SentencePiece tokenizer (an imported model's, or
    one a run started from such a model carries), the tokenizer its embedding was trained with. Word
    tokenizers and stats are rebuilt over the run's data."""
    from guidedvla.processor import PROCESSOR_KEY, TOKENIZER_KEY

    if TOKENIZER_KEY in extras:
        return {TOKENIZER_KEY: extras[TOKENIZER_KEY]}
    tokenizer = json.loads(extras[PROCESSOR_KEY]).get("tokenizer", {}) if PROCESSOR_KEY in extras else {}
    return {TOKENIZER_KEY: json.dumps(tokenizer)} if tokenizer.get("type") == "sentencepiece" else {}


RUN_FILE = "run.json"  # the settings a run folder was started with
# settings that do not change what a run computes, so a resume may change them
_RUN_FREE = ("threads",)


def run_settings(cfg: TrainConfig, data: Path, init: Path | None) -> dict[str, Any]:
    """What a run folder's results depend on: the config's fields (less `_RUN_FREE`), the dataset and `init`
    (absolute paths), as JSON values."""
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in _RUN_FREE}
    settings.update(data=str(data.resolve()), init=None if init is None else str(init.resolve()))
    # demo:NAME and relative paths compare as the file they name
    for key in ("depth_encoder", "stage1_init", "tokenizer"):
        if settings.get(key):
            settings[key] = str(resolve(settings[key]).resolve())
    return json.loads(json.dumps(settings))


def check_run_folder(out: Path, settings: dict[str, Any]) -> None:
    """UserError unless `out` is new or holds a run started with `settings`: a run resumed with other settings
    would return (or continue) a model that is not what was asked for. A run folder from before `run.json` is
    checked against its log's first start event (config only)."""
    path, log = out / RUN_FILE, out / "log.jsonl"
    if not (path.exists() or log.exists()):
        return
    try:
        if path.exists():
            saved = json.loads(path.read_text())
        else:  # a run folder from before run.json: its first line is the start event with the config
            with log.open() as f:
                saved = {k: v for k, v in json.loads(f.readline())["config"].items() if k not in _RUN_FREE}
        if not isinstance(saved, dict):
            raise TypeError(f"{type(saved).__name__}, not an object")
    except (json.JSONDecodeError, KeyError, TypeError, AttributeError):
        raise UserError(
            f"{path if path.exists() else log} is unreadable, so {out} cannot be resumed safely; "
            "pass another --out"
        ) from None
    differ = [k for k in saved if saved[k] != settings.get(k)]
    if differ:
        changes = "; ".join(f"{k}: {saved[k]!r} there, {settings.get(k)!r} now" for k in differ)
        raise UserError(
            f"{out} holds a run started with other settings ({changes}); pass another --out for a new run, "
            "or the same settings to resume it"
        )


def train(
    cfg: TrainConfig,
    data: str | Path,
    out: str | Path,
    init: str | Path | None = None,
    progress: bool = True,
    device: str | torch.device | None = None,
) -> Path:
    """The whole recipe into `out`: stage1/ (unless `init` is given), stage2/, and `model.safetensors`, trained
    on `device` (default cpu; `cfg.bf16`: bfloat16 autocast over float32 master weights).

    `out` is resumed when it was started with the same settings (`out/run.json`) and refused otherwise;
    `data`, `init` and the config's checkpoints may be `demo:NAME`."""
    from guidedvla.sim.tasks import SKILLS

    out, data, init = Path(out), resolve(data), (None if init is None else resolve(init))
    skill_classes = cfg.skill_num_classes or len(SKILLS)
    # everything stage 2 needs is checked before stage 1 spends its hours
    guidance = cfg.guidance_config(skill_classes)
    if guidance.uses_depth and not cfg.depth_encoder:
        raise UserError(
            f"variant {cfg.variant} has depth heads, which read a frozen depth encoder: pass --depth-encoder "
            "(a file from `guidedvla train-depth`, or demo:depth)"
        )
    encoder = load_depth_encoder(cfg.depth_encoder) if guidance.uses_depth else None
    settings = run_settings(cfg, data, init)
    check_run_folder(out, settings)
    final = out / "model.safetensors"
    if final.exists():  # a finished run with these settings
        return final
    if cfg.threads:
        torch.set_num_threads(cfg.threads)

    stage1 = out / "stage1" / "model.safetensors"
    train_stage1 = init is None and not stage1.exists()
    if init is not None:
        base, base_extras = _plain_checkpoint(init, "--init", cfg.tokenizer)
    elif stage1.exists():  # stage 1 already done (a resumed run)
        base, stage1_extras = load_checkpoint(stage1)
        base_extras = kept_tokenizer(stage1_extras)
    elif cfg.stage1_init is not None:
        base, base_extras = _plain_checkpoint(cfg.stage1_init, "--stage1-init", cfg.tokenizer)
    else:
        base, base_extras = None, {}
    model_cfg = preset(cfg.model) if base is None else base.config
    frames, train_items, val_items, processor, collate, (train_eps, val_eps) = open_data(
        data, model_cfg, skill_classes, cfg.seed, base_extras, cfg.cameras
    )
    frames.preload()
    action_dims = int(frames.source.features["action"]["shape"][0])
    train_b = Batches(frames, train_items, collate, cfg.batch_size, cfg.step_seed)
    train_b1 = Batches(frames, train_items, collate, cfg.batch_size, cfg.step_seed, shift=cfg.augment_shift)
    val_b = Batches(frames, val_items, collate, cfg.batch_size, cfg.seed) if len(val_items) else None
    log = JsonlLog(out / "log.jsonl")
    extras = {
        "processor": processor.to_json(),
        "skills": json.dumps(list(SKILLS)[:skill_classes] if cfg.skill_num_classes is None else []),
        "train": json.dumps(
            {
                "config": dataclasses.asdict(cfg),
                "data": str(data),
                "init": str(init) if init else None,
                "train_episodes": train_eps,
                "val_episodes": val_eps,
            }
        ),
    }
    # recorded once the inputs have opened, so a start that failed on them does not claim the folder
    atomic_write_json(out / RUN_FILE, settings)
    log.write(
        {
            "event": "start",
            "frames_train": int(len(train_items)),
            "frames_val": int(len(val_items)),
            "config": dataclasses.asdict(cfg),
        }
    )

    if train_stage1:
        if base is None:
            torch.manual_seed(cfg.seed)
            base = Pi0Model(model_cfg)
        base = run_stage(
            place_model(base, device or "cpu"),
            1,
            cfg.stage1_steps,
            cfg.lr,
            cfg,
            train_b1,
            val_b,
            action_dims,
            out / "stage1",
            log,
            progress,
        )
        save_checkpoint(stage1, base, extras)
    torch.manual_seed(cfg.seed + 1)
    model = Pi0Model.from_pi0(base, guidance, encoder) if guidance.enabled else base
    place_model(model, device or "cpu")
    if cfg.freeze_prefix_stage2:
        _freeze_prefix(model)
    model = run_stage(
        model,
        2,
        cfg.stage2_steps,
        cfg.stage2_lr,
        cfg,
        train_b,
        val_b,
        action_dims,
        out / "stage2",
        log,
        progress,
    )
    save_checkpoint(final, model, extras)
    log.write({"event": "done", "model": str(final)})
    return final


def finetune(
    model: Pi0Model,
    data_root: str | Path,
    *,
    guidance: GuidanceConfig,
    steps: int,
    batch_size: int = 16,
    lr: float = 1e-4,
    seed: int = 0,
    progress: bool = False,
    out: str | Path | None = None,
) -> Pi0Model:
    """A copy of `model` fine-tuned for `steps` with `guidance` (e.g. the clamped-mass loss at alpha, or the
    soft-accuracy control at gamma), prefix frozen; used by the factor-quality sweeps."""
    import tempfile

    cfg = TrainConfig(
        bf16=model.compute_dtype == torch.bfloat16,  # a bfloat16 model: autocast over float32 master weights
        variant=guidance.variant,
        stage1_steps=0,
        stage2_steps=steps,
        batch_size=batch_size,
        stage2_lr=lr,
        warmup_steps=min(50, max(1, steps // 10)),
        val_every=10**9,
        ckpt_every=max(1, steps // 4),
        log_every=max(1, steps // 10),
        seed=seed,
        skill_num_classes=guidance.skill_num_classes,
    )
    frames, train_items, _, _, collate, _ = open_data(
        data_root, model.config, guidance.skill_num_classes, seed
    )
    action_dims = int(frames.source.features["action"]["shape"][0])
    encoder = getattr(model, "depth_encoder", None)
    if model.guidance.enabled:
        tuned = Pi0Model(model.config, guidance, encoder)
        try:
            tuned.load_state_dict(model.state_dict(), strict=True)
        except RuntimeError:
            raise UserError(
                f"cannot fine-tune a {model.guidance.variant} model as {guidance.variant}: the head layout differs"
            ) from None
    else:
        tuned = Pi0Model.from_pi0(model, guidance, encoder)
    place_model(tuned, model.device)
    _freeze_prefix(tuned)
    tuned.depth_noise = model.depth_noise
    workdir = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="guidedvla-finetune-"))
    return run_stage(
        tuned,
        2,
        steps,
        lr,
        cfg,
        Batches(frames, train_items, collate, batch_size, seed),
        None,
        action_dims,
        workdir,
        JsonlLog(workdir / "log.jsonl"),
        progress,
    )


# --- the depth encoder -----------------------------------------------------------------------------------------


def train_depth_encoder(
    data: str | Path,
    out: str | Path,
    steps: int = 2000,
    batch_size: int = 32,
    lr: float = 2e-3,
    seed: int = 0,
    progress: bool = True,
    device: str | torch.device | None = None,
) -> dict[str, float]:
    """Train TinyDepthNet (front RGB -> metric depth, L1) on `device` (default cpu) on a suite dataset, then
    freeze and save it; returns
    held-out (validation-episode) depth errors: abs_rel, rmse (m), delta1 (share within 1.25x)."""
    from guidedvla.data.batches import FrameDataset, split_episodes

    torch.manual_seed(seed)
    frames = FrameDataset(data, horizon=1, object_targets=False, cache_episodes=10**6)
    if "observation.depth" not in frames.source.features:
        raise UserError(f"{data} has no observation.depth; collect it with depth to train the depth encoder")
    frames.preload()
    train_eps, val_eps = split_episodes(frames.source.num_episodes, 0.07, seed)
    pick = {e: np.array(frames.episode_items(e)) for e in frames.episodes}
    train_items = np.concatenate([pick[e] for e in train_eps])
    val_items = np.concatenate([pick[e] for e in val_eps]) if val_eps else train_items

    def batch(items, rng):
        idx = rng.choice(items, size=batch_size)
        return depth_pairs([frames[int(i)] for i in idx])

    net = TinyDepthNet().to(device or "cpu")
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    rng = np.random.default_rng(seed)
    for step in tqdm(range(steps), desc="depth encoder", disable=not progress, dynamic_ncols=True):
        for g in opt.param_groups:
            g["lr"] = lr_at(step, steps, lr, min(100, steps // 10 + 1))
        rgb, depth = (t.to(model_device(net)) for t in batch(train_items, rng))
        loss = (net(rgb) - depth).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    metrics = depth_errors(net, frames, val_items)
    out = Path(out)
    save_tensors(
        out,
        {k: v.cpu().contiguous() for k, v in net.state_dict().items()},
        {
            "feature_dim": str(net.feature_dim),
            "max_depth": str(net.max_depth),
            "metrics": json.dumps(metrics),
            "data": str(data),
            "steps": str(steps),
        },
    )
    return metrics


def depth_pairs(items: list[dict]) -> tuple[torch.Tensor, torch.Tensor]:
    """(front RGB [B, 3, S, S], its depth [B, S, S] in metres) of FrameDataset items: the depth map, stored at
    the camera's own resolution, resampled (nearest, so no depth is made up at edges) onto the model image."""
    rgb = torch.stack([item["images"][0] for item in items])
    depth = torch.stack([item["depth"] for item in items])
    if depth.shape[-2:] != rgb.shape[-2:]:
        depth = torch.nn.functional.interpolate(depth[:, None], size=rgb.shape[-2:], mode="nearest")[:, 0]
    return rgb, depth


@torch.no_grad()
def depth_errors(net: TinyDepthNet, frames, items: np.ndarray, max_items: int = 512) -> dict[str, float]:
    items = items[:: max(1, len(items) // max_items)]
    pred, true = [], []
    for start in range(0, len(items), 64):
        rgb, depth = depth_pairs([frames[int(i)] for i in items[start : start + 64]])
        pred.append(net(rgb.to(model_device(net))).cpu())
        true.append(depth)
    p, t = torch.cat(pred).clamp_min(1e-3), torch.cat(true)
    valid = t > 1e-3
    p, t = p[valid], t[valid]
    ratio = torch.maximum(p / t, t / p)
    return {
        "abs_rel": float(((p - t).abs() / t).mean()),
        "rmse_m": float(((p - t) ** 2).mean().sqrt()),
        "delta1": float((ratio < 1.25).float().mean()),
        "frames": len(items),
    }
