"""Depth Anything 3 Small, the official GuidedVLA depth encoder, on this CPU: one 224 px image through the frozen
backbone (features of layers 5/7/9/11) under each `depth_precision`, interleaved, medians. The official code runs
it under float16 autocast on a machine without a bf16 GPU, a CPU included ("official"); "float32" is the
alternative for laptops. Random weights at the released sizes (none can be fetched): time does not depend on
them. Prints each precision's median and its ratio to float32, and the features' max abs difference from float32.

    .venv/bin/python benchmarks/bench_da3.py [--threads 1] [--repeats 5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
from _timing import interleaved_medians  # noqa: E402

from guidedvla.config import DA3Config  # noqa: E402
from guidedvla.model.da3 import DA3DepthEncoder  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    encoders = {p: DA3DepthEncoder(DA3Config.small(), 1024, precision=p).eval() for p in ("float32", "official")}
    encoders["official"].load_state_dict(encoders["float32"].state_dict())
    images = torch.rand(1, 3, 224, 224) * 2 - 1
    medians = interleaved_medians(
        {p: (lambda e=e: e.features(images)) for p, e in encoders.items()}, repeats=args.repeats, warmup=1
    )
    ref = encoders["float32"].features(images)
    print(f"DA3-Small, 1 image 224 px, {args.threads} thread(s), median of {args.repeats}:")
    for p, t in medians.items():
        diff = max(float((a - b).abs().max()) for a, b in zip(encoders[p].features(images), ref, strict=True))
        print(f"  {p:>9}: {t:.3f} s  x{t / medians['float32']:.2f} of float32  features max |diff| {diff:.2e}")


if __name__ == "__main__":
    main()
