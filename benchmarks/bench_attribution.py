"""Attribution time per frame (probes/attribution.py) as a ratio to one plain `sample_actions` of the same frame,
measured in the same run (interleaved medians): integrated gradients with its nodes through the Euler loop and
through one denoise step, gradient x input, attention rollout.

.venv/bin/python benchmarks/bench_attribution.py [--ckpt demo:guidedvla] [--ig-steps 32] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import interleaved_medians  # noqa: E402

from probes.attribution import Target, attribute, frame_observation  # noqa: E402
from probes.extract import batch_noise, frames_processor, load_model, open_frames  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--ckpt", default="demo:guidedvla")
    parser.add_argument("--data", default="demo:data")
    parser.add_argument("--ig-steps", type=int, default=32)
    parser.add_argument("--batch", type=int, default=8, help="IG path points per forward/backward")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = load_model(None, args.ckpt, device=args.device)
    frames = open_frames(args.data, model)
    obs = frame_observation(frames, 0, [10])
    noise = batch_noise(model, 0, 0, [10])
    processor = frames_processor(frames)
    target = Target().checked(
        model.config.action_horizon, processor.action_out_dims or processor.action_norm.size
    )
    n, b = args.ig_steps, args.batch
    fns = {
        "sample_actions": lambda: model.sample_actions(obs, noise=noise),
        f"ig {n} nodes, Euler loop": lambda: attribute(model, obs, noise, target, "ig", ig_steps=n, batch=b),
        f"ig {n} nodes, one step": lambda: attribute(
            model, obs, noise, target, "ig", ig_steps=n, mode="step", batch=b
        ),
        "gxi, Euler loop": lambda: attribute(model, obs, noise, target, "gxi"),
        "gxi, one step": lambda: attribute(model, obs, noise, target, "gxi", mode="step"),
        "rollout, every step": lambda: attribute(model, obs, noise, target, "rollout"),
    }
    times = interleaved_medians(fns, repeats=args.repeats, warmup=1)
    base = times["sample_actions"]
    print(
        f"{args.ckpt} on {args.device}, torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{model.config.num_steps} Euler steps, 1 frame; medians of {args.repeats}"
    )
    for name, t in times.items():
        print(f"{name:28s} {t * 1e3:9.1f} ms  {t / base:7.1f}x sample_actions")


if __name__ == "__main__":
    main()
