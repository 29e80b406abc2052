"""Small builders shared by the tests: a tiny model and a random observation for it."""

from __future__ import annotations

from pathlib import Path

import torch

from guidedvla.config import GemmaConfig, GuidanceConfig, Pi0Config, SiglipConfig
from guidedvla.model import Pi0Model
from guidedvla.observation import Observation

# Smaller than the `tiny` preset so the tests stay fast; still 8 heads, 2 guided layers of 8.
MINI = Pi0Config(
    lm=GemmaConfig(width=64, depth=8, mlp_dim=128, head_dim=16),
    expert=GemmaConfig(width=32, depth=8, mlp_dim=64, head_dim=16),
    vision=SiglipConfig(width=64, depth=2, mlp_dim=128, num_heads=1, patch_size=14, image_size=56),
    vocab_size=64,
    num_cameras=3,
    max_token_len=8,
    action_horizon=10,
)


def random_observation(cfg: Pi0Config = MINI, batch: int = 2, seed: int = 1) -> Observation:
    gen = torch.Generator().manual_seed(seed)
    s = cfg.vision.image_size
    masks = torch.ones(batch, cfg.num_cameras, dtype=torch.bool)
    masks[-1, -1] = False
    tokens = torch.randint(0, cfg.vocab_size, (batch, cfg.max_token_len), generator=gen)
    token_masks = torch.ones(batch, cfg.max_token_len, dtype=torch.bool)
    token_masks[-1, cfg.max_token_len // 2 :] = False
    return Observation(
        images=torch.rand(batch, cfg.num_cameras, 3, s, s, generator=gen) * 2 - 1,
        image_masks=masks,
        tokens=tokens,
        token_masks=token_masks,
        state=torch.randn(batch, cfg.action_dim, generator=gen),
    )


def perturb_weights(model: torch.nn.Module, scale: float = 0.05, seed: int = 3) -> None:
    """Give zero-initialised parameters (fusion, norms) non-zero values, as training would."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=gen) * scale)


def guided(variant: str = "all", base: Pi0Model | None = None, **kw) -> Pi0Model:
    base = base or Pi0Model(MINI).eval()
    return Pi0Model.from_pi0(base, GuidanceConfig(variant=variant, **kw)).eval()


# LIBERO-style instructions: enough text for the SentencePiece trainer to fill a small vocabulary
_SP_OBJECTS = (
    "black bowl",
    "plate",
    "cream cheese",
    "alphabet soup",
    "ketchup",
    "tomato sauce",
    "butter",
    "milk",
)
_SP_VERBS = ("pick up the", "put the", "open the", "close the", "turn on the", "push the")
SP_SENTENCES = tuple(
    f"{v} {o} and place it in the {p}" for v in _SP_VERBS for o in _SP_OBJECTS for p in _SP_OBJECTS
)


def sentencepiece_model(vocab_size: int = 64) -> bytes:
    """A tiny SentencePiece model proto (what a `tokenizer.model` file holds), trained offline on LIBERO-style
    instructions with PaliGemma's special ids (pad 0, eos 1, bos 2, unk 3), "\\n" one piece as in PaliGemma, no
    dummy prefix; at most `vocab_size` pieces (64 fits MINI's embedding)."""
    import io

    import sentencepiece

    proto = io.BytesIO()
    sentencepiece.SentencePieceTrainer.train(
        sentence_iterator=iter(SP_SENTENCES),
        model_writer=proto,
        vocab_size=vocab_size,
        hard_vocab_limit=False,
        pad_id=0,
        eos_id=1,
        bos_id=2,
        unk_id=3,
        user_defined_symbols=["\n"],
        normalization_rule_name="identity",
        add_dummy_prefix=False,
        remove_extra_whitespaces=False,
        num_threads=1,
        minloglevel=2,
    )
    return proto.getvalue()


def write_openpi_norm_stats(checkpoint_dir, repo: str, state, actions) -> Path:
    """`checkpoint_dir/assets/<repo>/norm_stats.json` in openpi's layout from (mean, std) pairs of lists, with
    q01/q99 filled in as openpi's files have them (pi0 never reads them)."""
    import json

    path = Path(checkpoint_dir) / "assets" / repo / "norm_stats.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    stats = {}
    for key, (mean, std) in (("state", state), ("actions", actions)):
        low = [m - 2 * s for m, s in zip(mean, std, strict=True)]
        high = [m + 2 * s for m, s in zip(mean, std, strict=True)]
        stats[key] = {"mean": list(mean), "std": list(std), "q01": low, "q99": high}
    path.write_text(json.dumps({"norm_stats": stats}, indent=2))
    return path


# openpi norm stats of a LIBERO checkpoint, (mean, std) per key: state = eef position, axis-angle, two gripper
# fingers (one constant, std 0: openpi divides by its eps alone); actions = 6 deltas + gripper
LIBERO_STATE = ([0.1, -0.2, 1.5, 3.0, 0.0, -1.0, 0.02, -0.02], [0.3, 0.2, 0.1, 1.0, 0.5, 0.7, 0.01, 0.0])
LIBERO_ACTIONS = ([0.01, 0.0, -0.03, 0.0, 0.0, 0.001, -0.2], [0.3, 0.4, 0.5, 0.03, 0.05, 0.07, 0.98])


def wait_for(condition, timeout: float = 20.0, period: float = 0.05) -> bool:
    """Poll `condition()` until it holds or `timeout` seconds pass; its last value (for `assert wait_for(...)`)."""
    import time

    deadline = time.monotonic() + timeout
    while not condition() and time.monotonic() < deadline:
        time.sleep(period)
    return bool(condition())
