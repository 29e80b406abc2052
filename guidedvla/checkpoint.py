"""Checkpoints: our own single-file format, and import of openpi / lerobot pi0 checkpoints. safetensors only (no
pickle anywhere).

Our format: one `.safetensors` file whose metadata holds `guidedvla.format` = "1", `guidedvla.config` (model +
guidance JSON) and any string extras (tokenizer, normalisation stats, training provenance). Imports:
  openpi  PyTorch `model.safetensors` with openpi key names (as converted by openpi's convert script);
  lerobot a checkpoint directory with `model.safetensors` (keys prefixed `model.`) and `config.json`.
Either may store only one of the tied `lm_head` / `embed_tokens`, and may lack the expert's unused `lm_head`;
without a config the model dimensions are inferred from the tensor shapes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open

from guidedvla import config as _config
from guidedvla import official
from guidedvla.atomic import save_tensors
from guidedvla.config import GemmaConfig, Pi0Config, SiglipConfig
from guidedvla.errors import UserError
from guidedvla.model import Pi0Model
from guidedvla.observation import require_finite
from guidedvla.processor import MISSING_KEY, PROCESSOR_KEY, SOURCE_KEY

FORMAT_KEY, CONFIG_KEY = "guidedvla.format", "guidedvla.config"
PALI = "paligemma_with_expert.paligemma."
LM = PALI + "model.language_model."
EMBED, LM_HEAD = LM + "embed_tokens.weight", PALI + "lm_head.weight"
EXPERT = "paligemma_with_expert.gemma_expert."
VISION = PALI + "model.vision_tower.vision_model."


def save_checkpoint(path: str | Path, model: Pi0Model, extras: dict[str, str] | None = None) -> None:
    """Write `model` (weights + config) and string `extras` to one safetensors file, atomically."""
    state = {k: v.detach().contiguous() for k, v in model.state_dict().items() if k != LM_HEAD}  # tied copy
    meta = {FORMAT_KEY: "1", CONFIG_KEY: _config.dumps(model.config, model.guidance)}
    for k, v in (extras or {}).items():
        if not isinstance(v, str):
            raise TypeError(f"checkpoint extra {k!r} must be a string (JSON-encode it)")
        meta[k] = v
    save_tensors(path, state, meta)


def read_safetensors(path: Path, what: str = "checkpoint") -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata) of a safetensors file of weights; UserError naming `what` and the file when it is
    missing, unreadable (truncated, corrupt) or holds a NaN or an infinity (naming the first such tensor)."""
    if not path.exists():
        raise UserError(f"{what} {path} does not exist; check the path")
    try:
        with safe_open(str(path), framework="pt") as f:  # one open: the metadata and the tensors
            meta = f.metadata() or {}
            tensors = {key: f.get_tensor(key) for key in f.keys()}  # noqa: SIM118 (safe_open is not a dict)
    except (SafetensorError, OSError, ValueError) as err:
        raise UserError(
            f"{what} {path} is not a readable safetensors file (truncated or corrupt?): {err}"
        ) from None
    for key, tensor in tensors.items():  # NaN weights would only show up as all-NaN actions
        require_finite(tensor, f"{what} {path} tensor {key}", "the file is corrupt or from a diverged run")
    return tensors, meta


def _file_kind(path: Path) -> str:
    """"ours" (our format's metadata), "official" (the official GuidedVLA key layout) or "other", from the
    header alone; "other" also for an unreadable file (read_safetensors then says what is wrong with it)."""
    try:
        with safe_open(str(path), framework="pt") as f:
            if (f.metadata() or {}).get(FORMAT_KEY) == "1":
                return "ours"
            return "official" if official.is_official(dict.fromkeys(f.keys())) else "other"
    except (SafetensorError, OSError, ValueError):
        return "other"


def is_official_checkpoint(path: str | Path) -> bool:
    """Whether `path` (a file or a folder with model.safetensors) holds an official GuidedVLA checkpoint; reads
    the header only."""
    path = Path(path)
    weights = path / "model.safetensors" if path.is_dir() else path
    return weights.is_file() and _file_kind(weights) == "official"


def _load_into(model: Pi0Model, state: dict[str, torch.Tensor], source: Path) -> Pi0Model:
    expected = model.state_dict()
    for key, tensor in state.items():
        if key in expected and tuple(expected[key].shape) != tuple(tensor.shape):
            raise UserError(
                f"checkpoint {source} does not match its config: {key} has shape {tuple(tensor.shape)}, the model "
                f"expects {tuple(expected[key].shape)}"
            )
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        some = (missing or unexpected)[:3]
        what = "lacks" if missing else "has unexpected"
        raise UserError(
            f"checkpoint {source} {what} {len(missing or unexpected)} tensors for this model (e.g. {some}); "
            "it was written for a different architecture"
        )
    if not next(model.parameters()).is_meta:
        model.load_state_dict(state, strict=True)
        return model.eval()
    # a model built on the meta device takes the file's tensors as they are (one copy of the weights in memory);
    # a parameter shared by two modules (lm_head tied to embed_tokens) is shared again after
    first: dict[int, str] = {}
    tied = {n: first.setdefault(id(p), n) for n, p in model.named_parameters(remove_duplicate=False)}
    # in the model's own dtypes, as a copy into built parameters would give (a file saved from a bfloat16-placed
    # model holds bfloat16 tensors)
    state = {k: v if v.dtype == expected[k].dtype else v.to(expected[k].dtype) for k, v in state.items()}
    model.load_state_dict(state, strict=True, assign=True)
    for alias, name in tied.items():
        if alias != name:
            owner, _, attr = alias.rpartition(".")
            setattr(model.get_submodule(owner), attr, model.get_parameter(name))
    return model.eval()


def _fill_tied(state: dict[str, torch.Tensor]) -> None:
    """lm_head and embed_tokens are tied in pi0; checkpoints may carry either. The expert lm_head is unused."""
    if EMBED not in state and LM_HEAD in state:
        state[EMBED] = state[LM_HEAD]
    if LM_HEAD not in state and EMBED in state:
        state[LM_HEAD] = state[EMBED]
    if EXPERT + "lm_head.weight" not in state and EMBED in state:
        state[EXPERT + "lm_head.weight"] = torch.zeros(state[EMBED].shape[0], expert_width(state))


PI05_NORM = EXPERT + "model.norm.dense.weight"  # pi0.5's adaptive final expert norm


def is_pi05(state: dict) -> bool:
    """Whether a state dict is a pi0.5 one (the action expert's norms are adaptive: `*.dense`)."""
    return PI05_NORM in state


def expert_width(state: dict) -> int:
    """The action expert's width, from its final norm (pi0: weight [D]; pi0.5: dense [3D, D])."""
    return state[PI05_NORM].shape[1] if is_pi05(state) else state[EXPERT + "model.norm.weight"].shape[0]


def _family_fixups(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """lerobot's key fix-ups (`_fix_pytorch_state_dict_keys`). pi0: time_mlp_* -> action_time_mlp_*. pi0.5:
    action_time_mlp_* -> time_mlp_*, no state_proj, and the expert norms' plain `.weight`s dropped (its norms
    are adaptive)."""
    if not is_pi05(state):
        return {("action_" + k if k.startswith("time_mlp_") else k): v for k, v in state.items()}
    norms = r"(layers\.\d+\.(input|post_attention)_layernorm|norm)\.weight$"
    plain_norm = re.compile(re.escape(EXPERT + "model.") + norms)
    return {
        (k.removeprefix("action_") if k.startswith("action_time_mlp_") else k): v
        for k, v in state.items()
        if not k.startswith("state_proj.") and not plain_norm.match(k)
    }


def _count(state: dict, prefix: str) -> int:
    pattern = re.compile(re.escape(prefix) + r"(\d+)\.")
    return 1 + max((int(m.group(1)) for k in state if (m := pattern.match(k))), default=-1)


def infer_config(
    state: dict[str, torch.Tensor],
    num_cameras: int = 3,
    max_token_len: int = 48,
    vision_heads: int | None = None,
) -> Pi0Config:
    """Model dimensions from tensor shapes (pi0: one KV head; SigLIP head count is not in the shapes: So400m's
    1152 width means 16 heads, other widths assume 64-wide heads unless `vision_heads` is given)."""

    def gemma(prefix: str, width: int) -> GemmaConfig:
        layer0 = prefix + "layers.0."
        # an official GuidedVLA expert layer keeps the pretrained attention under self_attn.origin
        attn = layer0 + ("self_attn.origin." if layer0 + "self_attn.origin.k_proj.weight" in state else "self_attn.")
        head_dim = state[attn + "k_proj.weight"].shape[0]
        return GemmaConfig(
            width=width,
            depth=_count(state, prefix + "layers."),
            mlp_dim=state[layer0 + "mlp.gate_proj.weight"].shape[0],
            num_heads=state[attn + "o_proj.weight"].shape[1] // head_dim,
            num_kv_heads=1,
            head_dim=head_dim,
        )

    embed = state[EMBED]
    lm = gemma(LM, embed.shape[1])
    expert_prefix = EXPERT + "model."
    expert = gemma(expert_prefix, expert_width(state))
    patch = state[VISION + "embeddings.patch_embedding.weight"]
    width = patch.shape[0]
    tokens = state[VISION + "embeddings.position_embedding.weight"].shape[0]
    heads = vision_heads or (16 if width == 1152 else width // 64 if width % 64 == 0 else None)
    if heads is None:
        raise UserError(
            f"cannot infer the SigLIP head count for width {width}; pass a config with the checkpoint"
        )
    vision = SiglipConfig(
        width=width,
        depth=_count(state, VISION + "encoder.layers."),
        mlp_dim=state[VISION + "encoder.layers.0.mlp.fc1.weight"].shape[0],
        num_heads=heads,
        patch_size=patch.shape[-1],
        image_size=math.isqrt(tokens) * patch.shape[-1],
    )
    return Pi0Config(
        lm=lm,
        expert=expert,
        vision=vision,
        vocab_size=embed.shape[0],
        num_cameras=num_cameras,
        max_token_len=max_token_len,
        family="pi05" if is_pi05(state) else "pi0",
        action_dim=state["action_in_proj.weight"].shape[1],
    )


def _lerobot_hints(config_path: Path) -> dict:
    """num_cameras / max_token_len / action_horizon from a lerobot PI0Config config.json, where it says them."""
    try:
        cfg = json.loads(config_path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise UserError(f"{config_path} is not valid JSON: {err}") from None
    hints = {}
    features = cfg.get("input_features") or {}
    cams = [k for k, v in features.items() if isinstance(v, dict) and v.get("type") == "VISUAL"]
    if cams:
        hints["num_cameras"] = max(len(cams), cfg.get("empty_cameras", 0) + len(cams))
    if "tokenizer_max_length" in cfg:
        hints["max_token_len"] = int(cfg["tokenizer_max_length"])
    if "chunk_size" in cfg:
        hints["action_horizon"] = int(cfg["chunk_size"])
    return hints


def import_pi0(
    path: str | Path,
    config: Pi0Config | None = None,
    num_cameras: int | None = None,
    max_token_len: int | None = None,
    action_horizon: int | None = None,
    vision_heads: int | None = None,
    state: dict[str, torch.Tensor] | None = None,
) -> Pi0Model:
    """Load an openpi `model.safetensors` or a lerobot pi0 / pi0.5 checkpoint folder into a plain model (the
    family from the keys: adaptive expert norms are pi0.5). Without a config, dimensions come from the shapes;
    cameras, token length and horizon (not in the shapes) from the arguments, else the lerobot config.json, else
    the defaults (3 cameras, 48 tokens for pi0 / 200 for pi0.5, horizon 50)."""
    path = Path(path)
    hints = {}
    if path.is_dir():
        if (path / "config.json").exists():
            hints = _lerobot_hints(path / "config.json")
        path = path / "model.safetensors"
    if state is None:  # `state`: the file's tensors, when the caller has read them already
        state, _ = read_safetensors(path)
    if state and all(k.startswith("model.") for k in state):
        state = {k[len("model.") :]: v for k, v in state.items()}  # lerobot PI0Policy prefix
    state = _family_fixups(state)
    if EMBED not in state and LM_HEAD not in state:
        raise UserError(
            f"{path} has no pi0 language-model embedding (embed_tokens / lm_head); is it a pi0-family checkpoint?"
        )
    _fill_tied(state)
    if config is None:
        default_len = 200 if is_pi05(state) else 48  # openpi / lerobot prompt lengths of pi0.5 and pi0
        try:
            config = infer_config(
                state,
                num_cameras=num_cameras or hints.get("num_cameras", 3),
                max_token_len=max_token_len or hints.get("max_token_len", default_len),
                vision_heads=vision_heads,
            )
        except KeyError as err:
            raise UserError(
                f"{path} lacks the pi0 / pi0.5 tensor {err.args[0]}; is it a pi0-family checkpoint?"
            ) from None
        config = dataclasses.replace(config, action_horizon=action_horizon or hints.get("action_horizon", 50))
    return _load_into(Pi0Model(config), state, path)


def import_official(
    folder: str | Path, tokenizer: str | Path | None = None, weights: str | Path | None = None
) -> tuple[Pi0Model, dict[str, str]]:
    """An official GuidedVLA checkpoint folder -> (model, extras) (`guidedvla.official` says how the config is
    inferred); `weights`: its safetensors file when not `folder/model.safetensors`. extras hold the serving
    processor (openpi norm stats, LIBERO delta actions, the PaliGemma SentencePiece tokenizer from `tokenizer`
    or beside the weights) when both are found; without them the model loads for inspection and the
    data-reading commands say what is missing (extra `guidedvla.missing`)."""
    folder = Path(folder)
    weights = Path(weights) if weights is not None else folder / "model.safetensors"
    state, _ = read_safetensors(weights)
    state = official.drop_unused(state)
    _fill_tied(state)
    config, guidance = official_config(state, weights, official.official_hints(folder))
    model = _load_into(Pi0Model(config, guidance), state, weights)
    del state
    extras = {SOURCE_KEY: "official"}
    processor, missing = official_processor(folder, config, tokenizer)
    if processor is not None:
        extras[PROCESSOR_KEY] = processor.to_json()
    else:
        extras[MISSING_KEY] = missing
    return model, extras


def official_config(
    state: dict[str, torch.Tensor], path: Path, hints: dict | None = None
) -> tuple[Pi0Config, _config.GuidanceConfig]:
    """The (model, guidance) configs of an official state dict (any device, meta included), `hints` as
    `official.official_hints`; UserError naming `path` and the keys when they cannot be mapped."""
    hints = hints or {}
    try:
        config = infer_config(state, vision_heads=hints.get("vision_heads"))
    except KeyError as err:
        raise UserError(f"official checkpoint {path} lacks the pi0 tensor {err.args[0]}") from None
    config = official.base_config(config, hints)
    ex = config.expert
    return config, official.guidance_from_keys(
        state, ex.depth, ex.num_heads, ex.head_dim, path, hints, config.vision.image_size
    )


def official_processor(folder: Path, config: Pi0Config, tokenizer: str | Path | None):
    """(the official serving pipeline of a checkpoint folder, None) or (None, one sentence saying what it
    lacks: the tokenizer, the norm stats). A tokenizer file that is there must be a SentencePiece model that
    fits the vocabulary (UserError otherwise)."""
    from guidedvla.openpi_assets import read_norm_stats
    from guidedvla.processor import Processor
    from guidedvla.tokenizer import check_vocab, load_sentencepiece

    lacks = []
    path = official.find_tokenizer(folder, tokenizer)
    sp = None
    if path is None:
        lacks.append("no PaliGemma tokenizer.model beside model.safetensors (pass --tokenizer PATH)")
    else:
        sp = load_sentencepiece(path)
        check_vocab(sp, config.vocab_size, f"tokenizer {path}")
    try:
        state_norm, action_norm = read_norm_stats(folder)
    except UserError as err:
        lacks.append(str(err).rstrip("."))
    if lacks:
        return None, f"official GuidedVLA checkpoint {folder} cannot read data: {'; '.join(lacks)}"
    processor = Processor.openpi(
        sp,
        state_norm,
        action_norm,
        num_views=config.num_cameras,
        max_token_len=config.max_token_len,
        image_size=config.vision.image_size,
    )
    return processor, None


def imported_tokenizer(folder: Path, config: Pi0Config, tokenizer: str | Path | None) -> dict[str, str]:
    """The extras of an imported openpi / lerobot checkpoint: its PaliGemma SentencePiece tokenizer (`tokenizer`,
    else a tokenizer.model beside the weights) as the bare `tokenizer` extra, or none."""
    from guidedvla.processor import TOKENIZER_KEY
    from guidedvla.tokenizer import check_vocab, load_sentencepiece

    path = official.find_tokenizer(folder, tokenizer)
    if path is None:
        return {}
    sp = load_sentencepiece(path)
    check_vocab(sp, config.vocab_size, f"tokenizer {path}")
    return {TOKENIZER_KEY: sp.to_json()}


def load_checkpoint(
    path: str | Path, tokenizer: str | Path | None = None
) -> tuple[Pi0Model, dict[str, str]]:
    """Our checkpoint -> (model, extras); an official GuidedVLA folder -> (model, extras with its processor,
    `import_official`); an openpi / lerobot pi0 or pi0.5 checkpoint -> (plain model, extras with its tokenizer
    when one is found). `demo:pi0` / `demo:guidedvla` name the shipped demo checkpoints. `tokenizer`: the
    PaliGemma SentencePiece model file of an imported checkpoint (default: a tokenizer.model beside its
    weights); our own checkpoints carry theirs."""
    from guidedvla.demo import resolve

    path = resolve(path)
    if path.is_dir():
        weights = path / "model.safetensors"
        if is_official_checkpoint(path):
            return import_official(path, tokenizer)
        if weights.exists() and _file_kind(weights) == "ours":  # e.g. a training run's folder
            return load_checkpoint(weights, tokenizer)
        model = import_pi0(path)
        return model, imported_tokenizer(path, model.config, tokenizer)
    if is_official_checkpoint(path):  # from the header: the weights are read once
        return import_official(path.parent, tokenizer, weights=path)
    state, meta = read_safetensors(path)
    if meta.get(FORMAT_KEY) != "1":
        model = import_pi0(path, state=state)  # the file is read once
        return model, imported_tokenizer(path.parent, model.config, tokenizer)
    try:
        model_cfg, guidance = _config.loads(meta[CONFIG_KEY])
    except (KeyError, ValueError, TypeError) as err:
        raise UserError(f"checkpoint {path} has an unreadable config in its metadata: {err}") from None
    _fill_tied(state)
    with torch.device("meta"):  # no random init of weights the file replaces (twice the memory at pi0 size)
        model = Pi0Model(model_cfg, guidance)
    model = _load_into(model, state, path)
    extras = {k: v for k, v in meta.items() if k not in (FORMAT_KEY, CONFIG_KEY)}
    return model, extras
