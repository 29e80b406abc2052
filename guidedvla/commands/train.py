"""`guidedvla train` (the two-stage recipe) and `guidedvla train-depth` (the frozen depth encoder)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from guidedvla.cli import (
    add_cameras_argument,
    add_device_arguments,
    add_tokenizer_argument,
    dataset_path,
    device_arg,
    existing_path,
    finite_float,
    non_negative_int,
    output_file,
    output_folder,
    positive_float,
    positive_int,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train", help="train pi0 / GuidedVLA on a suite dataset (stage 1 FM, stage 2 guidance)"
    )
    p.add_argument(
        "--config", default="demo", help="a preset (smoke, demo) or a JSON file of TrainConfig fields"
    )
    p.add_argument(
        "--data",
        required=True,
        type=dataset_path,
        help="LeRobot dataset folder, v3.0 or v2.1 (e.g. from `guidedvla collect`)",
    )
    p.add_argument(
        "--out",
        required=True,
        type=output_folder,
        help="run folder (resumed if it exists and was started with the same settings)",
    )
    p.add_argument(
        "--init", type=existing_path, help="start stage 2 from this checkpoint instead of training stage 1"
    )
    p.add_argument(
        "--stage1-init",
        type=existing_path,
        help="start stage 1 from this plain checkpoint's weights (e.g. to continue on a grown dataset)",
    )
    p.add_argument("--variant", help="stage-2 guidance variant: pi0, object, skill, depth, all, mixture")
    p.add_argument(
        "--semantics",
        choices=("project", "official"),
        help="where the factors live: project (every factor on the guided layers' branch, the default) or "
        "official (the public GuidedVLA code: object/skill losses on the origin heads, a branch in every layer)",
    )
    p.add_argument("--stage1-steps", type=non_negative_int)
    p.add_argument("--stage2-steps", type=non_negative_int)
    p.add_argument("--batch-size", type=positive_int)
    p.add_argument("--lr", type=positive_float, help="stage 1 peak learning rate")
    p.add_argument(
        "--stage1-ema",
        type=finite_float,
        help="stage 1 saves an exponential moving average of its weights with this decay (e.g. 0.999; 0: off)",
    )
    p.add_argument(
        "--augment-shift",
        type=non_negative_int,
        help="stage 1: random image shifts of up to this many pixels (0: off)",
    )
    p.add_argument(
        "--depth-encoder",
        type=existing_path,
        help="frozen depth encoder (.safetensors, demo:depth); the depth, all and mixture variants need one",
    )
    add_tokenizer_argument(p)
    add_cameras_argument(p)
    p.add_argument("--bf16", action="store_true", default=None, help="bf16 autocast (as --dtype bfloat16)")
    add_device_arguments(p)
    p.add_argument(
        "--threads", type=positive_int, help="torch threads (1 is faster on a busy 2-core machine)"
    )
    p.add_argument("--seed", type=non_negative_int)
    p.add_argument(
        "--sample-seed",
        type=non_negative_int,
        help="seed of the batches and noise only (default: --seed, which also fixes the validation split)",
    )
    p.set_defaults(func=run_train)

    d = sub.add_parser("train-depth", help="train the small depth encoder the depth heads read (then frozen)")
    d.add_argument(
        "--data", required=True, type=dataset_path, help="LeRobot v3 dataset with observation.depth"
    )
    d.add_argument("--out", required=True, type=output_file, help="output .safetensors")
    d.add_argument("--steps", type=positive_int, default=2000)
    d.add_argument("--batch-size", type=positive_int, default=32)
    d.add_argument("--seed", type=non_negative_int, default=0)
    d.add_argument(
        "--device",
        type=device_arg,
        default="auto",
        help="where the depth encoder trains: auto (cuda if torch sees one, else cpu), cpu, cuda or cuda:N",
    )
    d.set_defaults(func=run_depth)


def run_train(args: argparse.Namespace) -> int:
    from guidedvla.train import load_train_config, train

    cfg = load_train_config(
        args.config,
        variant=args.variant,
        semantics=args.semantics,
        stage1_steps=args.stage1_steps,
        stage2_steps=args.stage2_steps,
        batch_size=args.batch_size,
        lr=args.lr,
        stage1_ema=args.stage1_ema,
        sample_seed=args.sample_seed,
        augment_shift=args.augment_shift,
        depth_encoder=args.depth_encoder,
        tokenizer=None if args.tokenizer is None else str(args.tokenizer),
        cameras=args.cameras,
        stage1_init=args.stage1_init,
        # training in bfloat16 is autocast over float32 master weights (pure bf16 training broke pi0 in the paper)
        bf16=True if args.dtype == "bfloat16" else args.bf16,
        threads=args.threads,
        seed=args.seed,
    )
    finished = (Path(args.out) / "model.safetensors").exists()  # train() checks the settings match
    path = train(cfg, args.data, args.out, init=args.init, device=args.device)
    print(f"{path} was already trained with these settings; nothing to do" if finished else f"wrote {path}")
    return 0


def run_depth(args: argparse.Namespace) -> int:
    from guidedvla.train import train_depth_encoder

    metrics = train_depth_encoder(
        args.data, args.out, steps=args.steps, batch_size=args.batch_size, seed=args.seed, device=args.device
    )
    print(f"wrote {args.out}; held-out depth error: {json.dumps(metrics)}")
    return 0
