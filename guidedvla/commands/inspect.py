"""`guidedvla inspect`: one forward with a capture, printed as a table of where each head's attention goes."""

from __future__ import annotations

import argparse
import json

import torch

from guidedvla.capture import SKILL, Capture, Record, parse_place
from guidedvla.cli import (
    add_cameras_argument,
    add_device_arguments,
    add_tokenizer_argument,
    dataset_path,
    existing_path,
    non_negative_int,
    open_data,
)
from guidedvla.config import GuidanceConfig, Pi0Config, preset
from guidedvla.errors import UserError
from guidedvla.observation import Observation, require_finite


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("inspect", help="run one forward with a capture and print where each head attends")
    p.add_argument(
        "--ckpt",
        type=existing_path,
        help="checkpoint (.safetensors, lerobot folder, demo:NAME); default: a random model",
    )
    add_tokenizer_argument(p)
    p.add_argument("--preset", default="tiny", help="model size when no --ckpt is given (default: tiny)")
    p.add_argument("--variant", default="all", help="guidance variant of the random model (default: all)")
    p.add_argument(
        "--data",
        type=dataset_path,
        help="a LeRobot dataset, v3.0 or v2.1 (e.g. demo:data): inspect a real frame instead of noise",
    )
    add_cameras_argument(p)
    p.add_argument("--episode", type=non_negative_int, default=0)
    p.add_argument("--frame", type=non_negative_int, default=0)
    p.add_argument("--seed", type=non_negative_int, default=0)
    add_device_arguments(p)
    p.set_defaults(func=run)


def dataset_observation(
    model, extras: dict, root: str, episode: int, frame: int, cameras: str | None = None
) -> tuple[Observation, str]:
    """One frame of a dataset (v3.0 or v2.1, `cameras` mapped as `open_dataset` maps them) as the model sees it:
    through the checkpoint's processor (its camera slots, tokenizer and training statistics;
    `guidedvla.processor.processor_for`)."""
    from guidedvla.data.batches import Collate, FrameDataset
    from guidedvla.processor import processor_for

    cfg = model.config
    source = open_data(root, cameras)
    processor = processor_for(cfg, extras, source)
    frames = FrameDataset.for_model(source, cfg, processor=processor, object_targets=False)
    items = frames.episode_items(episode) if 0 <= episode < frames.source.num_episodes else None
    if items is None or not 0 <= frame < len(items):
        raise UserError(
            f"--episode {episode} --frame {frame} is not in {root}; it has {frames.source.num_episodes} episodes"
        )
    item = frames[items[frame]]
    batch = Collate(processor.tokenizer, cfg.max_token_len)([item])
    return batch.observation, f"episode {episode} frame {frame}: {item['prompt']!r}"


def random_observation(cfg: Pi0Config, seed: int = 0, batch: int = 1) -> Observation:
    """Random images, tokens and state shaped for `cfg`; with 3 camera slots the third is padded out, as the
    suite (2 cameras) feeds pi0."""
    gen = torch.Generator().manual_seed(seed)
    s = cfg.vision.image_size
    masks = torch.ones(batch, cfg.num_cameras, dtype=torch.bool)
    if cfg.num_cameras == 3:
        masks[:, 2] = False
    return Observation(
        images=torch.rand(batch, cfg.num_cameras, 3, s, s, generator=gen) * 2 - 1,
        image_masks=masks,
        tokens=torch.randint(4, cfg.vocab_size, (batch, cfg.max_token_len), generator=gen),
        token_masks=torch.ones(batch, cfg.max_token_len, dtype=torch.bool),
        state=torch.randn(batch, cfg.action_dim, generator=gen),
    )


def _entropy(p: torch.Tensor) -> float:
    """Entropy of a distribution over keys, normalised by log(number of keys it can reach): 1 = uniform."""
    support = int((p > 0).sum())
    if support <= 1:
        return 0.0
    return float(-(p[p > 0] * p[p > 0].log()).sum() / torch.log(torch.tensor(float(support))))


def head_table(model, record: Record) -> list[dict]:
    """One row per (layer, path, head): the action queries' mean attention mass per key block."""
    layout, guidance = model.key_layout(), model.guidance
    groups = {
        h: g
        for g in ("object", "skill", "depth", "free")
        for h in guidance.heads(g, model.config.expert.num_heads)
    }
    rows = []
    for place, fields in record.places.items():
        layer, path = parse_place(place)
        if layer is None:
            continue
        if "pattern" in fields:
            probs = fields["pattern"][0, :, layout.action_rows].mean(1)  # [head, key] over action queries
            for i, h in enumerate(record.heads[f"{place}.pattern"]):
                row = {"layer": layer, "path": path, "head": h, "group": groups.get(h, "-")}
                for v in range(layout.num_cameras):
                    row[f"cam{v}"] = float(probs[i, layout.camera(v)].sum())
                row["lang"] = float(probs[i, layout.language].sum())
                if layout.state_token:  # pi0.5 has none: its state is text in the prompt
                    row["state"] = float(probs[i, layout.state])
                row["actions"] = float(probs[i, layout.actions].sum())
                row["entropy"] = _entropy(probs[i])
                rows.append(row)
        if "depth_pattern" in fields:
            probs = fields["depth_pattern"][0, :, layout.action_rows].mean(1)
            for i, h in enumerate(record.heads[f"{place}.depth_pattern"]):
                rows.append(
                    {
                        "layer": layer,
                        "path": path,
                        "head": h,
                        "group": groups.get(h, "-"),
                        "depth": float(probs[i].sum()),
                        "entropy": _entropy(probs[i]),
                    }
                )
    return rows


def format_table(rows: list[dict]) -> str:
    cols = ["layer", "path", "head", "group"] + sorted(
        {k for r in rows for k in r} - {"layer", "path", "head", "group"},
        key=lambda k: (not k.startswith("cam"), k),
    )
    lines = ["  ".join(f"{c:>7}" for c in cols)]
    for r in rows:
        cells = [f"{r[c]:>7.3f}" if isinstance(r.get(c), float) else f"{r.get(c, ''):>7}" for c in cols]
        lines.append("  ".join(cells))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from guidedvla.model import Pi0Model

    torch.manual_seed(args.seed)
    if args.ckpt:
        from guidedvla.checkpoint import load_checkpoint

        model, extras = load_checkpoint(args.ckpt, args.tokenizer)
        source = args.ckpt
    else:
        try:
            cfg = preset(args.preset)
            guidance = GuidanceConfig(variant=args.variant)
        except (ValueError, TypeError) as err:
            raise UserError(str(err)) from None
        model = Pi0Model(cfg, guidance).eval()
        source = f"random {args.preset} model, variant {args.variant}"
    extras = extras if args.ckpt else {}
    from guidedvla.devices import place_model

    place_model(model, args.device, args.dtype)
    source += f" ({args.device}, {args.dtype})"
    if args.data:
        obs, what = dataset_observation(model, extras, args.data, args.episode, args.frame, args.cameras)
    else:
        obs, what = random_observation(model.config, args.seed), "a random observation"
    capture = Capture(heads="all", path="auto")
    actions, trace = model.sample_actions(obs, capture=capture)
    require_finite(actions, f"the action chunk {source} sampled", "its weights overflow on this input")
    record = trace.first
    print(
        f"{source} on {what}: guided layers {list(model.guided_layers) or 'none'}, first denoising step (t=1)"
    )
    print(
        "mean attention mass of the action queries per key block (cam = image patches; depth = depth tokens;"
    )
    print("entropy normalised to 1 = uniform over the keys a head can reach):")
    print(format_table(head_table(model, record)))
    if SKILL in record.places:
        probs = torch.softmax(record.get(SKILL, "logits")[0], -1)
        names = json.loads(extras.get("skills", "[]"))
        if len(names) != len(probs):  # no (or another) vocabulary stored: class indices
            names = [str(k) for k in range(len(probs))]
        print(
            "skill head distribution:",
            " ".join(f"{n}={p:.3f}" for n, p in zip(names, probs.tolist(), strict=True)),
        )
    print(f"sampled action chunk {tuple(actions.shape)}, first step: {actions[0, 0, :4].tolist()}")
    return 0
