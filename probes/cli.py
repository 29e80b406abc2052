"""Console scripts `guidedvla-probe` (report, extract) and `guidedvla-sweep` (factor-quality sweeps).

Bad input (a missing checkpoint, a dataset without masks or skill labels, an episode out of range, NaNs) is
printed as one sentence on stderr with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path

import torch

from guidedvla.cli import (
    Parser,
    add_cameras_argument,
    add_device_arguments,
    add_tokenizer_argument,
    dataset_path,
    dispatch,
    existing_path,
    non_negative_int,
    open_data,
    output_folder,
    positive_int,
)
from guidedvla.errors import UserError
from probes.embed import DEFAULT_TSNE, TSNE_METHODS
from probes.extract import ExtractSpec, extract, load_model, open_frames
from probes.sweep import DEFAULT_LEVELS, FACTORS, SweepConfig, run_sweep
from sessions import Session


def _step(args) -> str | int:
    """--step checked against what --capture-steps records, before any extraction runs."""
    text = args.step
    step: str | int = int(text) if text.isdigit() else text
    if step not in ("first", "mean") and not isinstance(step, int):
        raise UserError(f"--step {text!r} must be first, mean or a denoising step index such as 3")
    if args.capture_steps == "first" and step not in ("first", "mean", 0):
        raise UserError(f"--step {text} needs every denoising step recorded; drop --capture-steps first")
    return step


def _episodes(text: str | None) -> list[int] | None:
    if text is None:
        return None
    try:
        if ".." in text:
            lo, hi = text.split("..")
            return list(range(int(lo), int(hi) + 1))
        return [int(e) for e in text.split(",") if e]
    except ValueError:
        raise UserError(f"--episodes {text!r} must be a list like 0,1,2 or a range like 0..9") from None


def _levels(text: str | None, factor: str) -> tuple[float, ...]:
    if text is None:
        return DEFAULT_LEVELS[factor]
    try:
        return tuple(float(v) for v in text.split(",") if v)
    except ValueError:
        raise UserError(
            f"--levels {text!r} must be comma-separated numbers, e.g. 0.25,0.5,0.75,1.0"
        ) from None


def _spec(args) -> ExtractSpec:
    return ExtractSpec(steps=args.capture_steps, seed=args.seed, batch_size=args.batch_size)


def _sets_threads(command):
    """`command(args)` after `torch.set_num_threads(args.threads)`: every probe command takes --threads."""

    @functools.wraps(command)
    def threaded(args) -> int:
        torch.set_num_threads(args.threads)
        return command(args)

    return threaded


@_sets_threads
def cmd_report(args) -> int:
    from probes.report import build_report

    data = open_data(args.data, args.cameras, args.quiet)
    # with --ray the cluster fills the session first; the driver's models are held so the report reuses them
    held = _on_ray(args, args.session or Path(args.out) / "session", [args.ckpt, args.compare], data)
    results = build_report(
        args.ckpt,
        data,
        args.out,
        compare=args.compare,
        session_dir=args.session,
        spec=_spec(args),
        step=_step(args),
        episodes=_episodes(args.episodes),
        keyframe_episode=args.keyframe_episode,
        tsne_method=args.tsne,
        progress=not args.quiet,
        tokenizer=args.tokenizer,
        device=args.device,
        dtype=args.dtype,
    )
    for label, m in results["models"].items():
        gr = m["grounding"]
        grounded = (
            f"{gr['missing']}, heads ranked by {m['head_ranking']['by']}"
            if "missing" in gr
            else f"object heads mass {gr['object']['mass']:.3f} hit {gr['object']['hit']:.3f} "
            f"(chance {gr['mask_fraction']:.3f})"
        )
        print(
            f"{label} {m['checkpoint']['variant']}: {grounded}; "
            f"head-group kNN {m['decoupling']['knn_accuracy']:.3f}"
        )
    print(f"wrote {args.out}/report.html and results.json")
    del held
    return 0


def _on_ray(args, session_dir, checkpoints, data) -> list:
    """With --ray, the episodes the session lacks extracted on the cluster (`probes.distributed`); returns
    the driver's models, to be held while the records are read back."""
    if args.ray is None:
        return []
    from probes.cluster import check_address
    from probes.distributed import fill_session

    check_address(args.ray)  # a bad address is said before the checkpoints load (minutes at pi0 size)

    session = Session.open(session_dir, create=True)
    models, computed = fill_session(
        args.ray,
        [c for c in checkpoints if c is not None],
        data,
        session,
        _spec(args),
        episodes=_episodes(args.episodes),
        tokenizer=args.tokenizer,
        device=args.device,
        dtype=args.dtype,
        threads=args.threads,
        progress=not args.quiet,
    )
    print(f"{computed} episodes extracted on the Ray cluster {args.ray}")
    return models


@_sets_threads
def cmd_extract(args) -> int:
    session = Session.open(args.session, create=True)
    data = open_data(args.data, args.cameras, args.quiet)
    model = load_model(session, args.ckpt, args.tokenizer, args.device, args.dtype)
    frames = open_frames(data, model)
    _on_ray(args, session.root, [args.ckpt], data)  # the cluster fills the session; `extract` reads it back
    records = extract(
        model, frames, session, _spec(args), episodes=_episodes(args.episodes), progress=not args.quiet
    )
    print(f"{len(records)} episodes, {sum(r.num_frames for r in records)} frames cached in {session.root}")
    return 0


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ckpt", required=True, type=existing_path, help="checkpoint (.safetensors, demo:NAME)")
    add_tokenizer_argument(p)
    p.add_argument(
        "--data",
        required=True,
        type=dataset_path,
        help="LeRobot dataset (v3.0 or v2.1); object masks and skill labels where the probes need them",
    )
    add_cameras_argument(p)
    p.add_argument("--episodes", help="episodes to use: 0,1,2 or 0..9 (default: all)")
    p.add_argument(
        "--capture-steps",
        choices=("all", "first"),
        default="all",
        help="steps the extraction records: all (the workbench reads the same records) or first (10x cheaper)",
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="noise seed (per episode and frame)")
    p.add_argument("--batch-size", type=positive_int, default=16)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _threads(p)
    add_device_arguments(p)
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="extract the episodes the session lacks on this Ray cluster, one model per worker ('local': a "
        "local one; HOST:PORT or ray://HOST:PORT: the session folder must be shared by every node)",
    )


def probe_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="guidedvla-probe", description="What the action decoder's heads know.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    rep = sub.add_parser("report", help="write report.html, results.json and figures")
    _common(rep)
    rep.add_argument(
        "--compare",
        type=existing_path,
        help="a second checkpoint (e.g. the mixture or pi0) probed the same way",
    )
    rep.add_argument("--out", required=True, type=output_folder, help="output folder")
    rep.add_argument(
        "--session", type=output_folder, help="session folder for the cache and sweeps (default OUT/session)"
    )
    rep.add_argument(
        "--keyframe-episode", type=non_negative_int, help="episode of the keyframe grid (default: the first)"
    )
    rep.add_argument(
        "--tsne",
        default=DEFAULT_TSNE,
        choices=TSNE_METHODS,
        help=f"t-SNE implementation (default {DEFAULT_TSNE}: openTSNE's objective with exact neighbours, a faster "
        "FFT repulsion and a shorter schedule; opentsne: openTSNE's defaults)",
    )
    rep.add_argument(
        "--step", default="first", help="denoising step the probes read: first (t=1), mean, or an index"
    )
    rep.set_defaults(func=cmd_report)
    ext = sub.add_parser("extract", help="cache the extraction of a checkpoint over a dataset in a session")
    _common(ext)
    ext.add_argument("--session", required=True, type=output_folder)
    ext.set_defaults(func=cmd_extract)
    return parser


def _threads(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--threads",
        type=positive_int,
        default=1,
        help="torch threads (default 1: on a shared 2-core machine 2 threads "
        "made extraction 2.5x slower, see benchmarks/bench_probes.py)",
    )


def probe_main(argv: list[str] | None = None) -> int:
    return dispatch(probe_parser(), argv)


@_sets_threads
def cmd_sweep(args) -> int:
    config = SweepConfig(
        factor=args.factor,
        levels=_levels(args.levels, args.factor),
        mode=args.mode or ("inference" if args.factor == "depth" else "finetune"),
        episodes=args.episodes,
        probe_episodes=args.probe_episodes,
        tasks=tuple(args.tasks.split(",")) if args.tasks else None,
        condition=args.condition,
        finetune_steps=args.steps,
        batch_size=args.batch_size,
        seed=args.seed,
        device=args.device,
        dtype=args.dtype,
    )
    rows = run_sweep(config, args.ckpt, args.data, args.session, workers=args.workers, ray_address=args.ray)
    for row in rows:
        if "error" in row:
            print(f"level {row['level']:g}: failed: {row['error']}")
        else:
            q = row["quality"]
            control = (
                f" (heads {q['control_heads']} without depth: {q['control_r2']:.3f})"
                if q.get("control_r2") is not None
                else ""
            )
            print(
                f"level {row['level']:g}: {q['metric']} {q['value']:.3f}{control}, success {row['success']:.3f} "
                f"[{row['ci'][0]:.3f}, {row['ci'][1]:.3f}] over {row['episodes']} episodes"
            )
    if args.json:
        print(json.dumps(rows))
    return 0 if all("error" not in r for r in rows) else 1


def sweep_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="guidedvla-sweep", description="Factor-quality sweeps (paper appendix).")
    parser.add_argument("factor", choices=FACTORS)
    parser.add_argument(
        "--ckpt", required=True, type=existing_path, help="checkpoint (.safetensors, demo:NAME)"
    )
    parser.add_argument(
        "--data",
        required=True,
        type=dataset_path,
        help="dataset to fine-tune on and to measure the quality on",
    )
    parser.add_argument("--levels", help="comma-separated levels in [0, 1] (default: the paper's)")
    parser.add_argument("--episodes", type=positive_int, default=20, help="closed-loop episodes per cell")
    parser.add_argument(
        "--session",
        required=True,
        type=output_folder,
        help="session folder (cells, cache, fine-tuned models)",
    )
    parser.add_argument("--mode", choices=["finetune", "inference"], help="default: inference for depth")
    parser.add_argument("--tasks", help="comma-separated suite tasks to roll out (default: the dataset's)")
    parser.add_argument("--condition", default="none", help="perturbation of the rollouts, e.g. layout:2")
    parser.add_argument(
        "--probe-episodes", type=positive_int, help="dataset episodes used to measure the quality"
    )
    parser.add_argument("--steps", type=positive_int, default=300, help="fine-tuning steps per cell")
    parser.add_argument("--batch-size", type=positive_int, default=16)
    parser.add_argument("--seed", type=non_negative_int, default=0)
    parser.add_argument("--workers", type=positive_int, default=2, help="local worker processes (default 2)")
    parser.add_argument(
        "--ray", metavar="ADDRESS", help="run cells on this Ray cluster ('local': a local one)"
    )
    parser.add_argument("--json", action="store_true", help="also print the rows as JSON")
    _threads(parser)
    add_device_arguments(parser)
    parser.set_defaults(func=cmd_sweep)
    return parser


def sweep_main(argv: list[str] | None = None) -> int:
    return dispatch(sweep_parser(), argv)


if __name__ == "__main__":
    sys.exit(probe_main())
