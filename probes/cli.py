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
from probes.sweep import DEFAULT_LEVELS, FACTORS, SweepConfig, run_sweep, slope_test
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
    from probes.report import build_report, sections

    wanted = sections(  # a bad flag or combination is said before anything loads
        args.headscan, args.headscan_stride, args.headscan_top_k, args.headscan_scenes, args.attribution,
        args.attribution_frames, args.attribution_mode, args.attribution_ig_steps, args.sae_place, args.sae_width,
        args.sae_k, args.sae_steps,
    )  # fmt: skip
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
        sections=wanted,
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
        if "headscan" in m:
            top = m["headscan"]["rows"][0]
            print(
                f"{label} head scan ({m['headscan']['mode']}): largest change layer {top['layer']} head "
                f"{top['head']} ({top['group']}) {top['to_original']['mean']:.4f} to the original chunk"
            )
        if "attribution" in m:
            print(f"{label} {m['attribution']['randomisation']['verdict']}")
        if "sae" in m:
            s = m["sae"]
            print(
                f"{label} SAE: {s['skipped']}"
                if "skipped" in s
                else f"{label} SAE {s['place']}: variance explained {s['variance_explained']['test']:.3f} held out, "
                f"flow-matching loss {s['fm_loss']['clean']:.4f} -> {s['fm_loss']['sae']:.4f} with it"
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


@_sets_threads
def cmd_sae(args) -> int:
    from probes import sae

    out = Path(args.out)
    # bad --place, --k or --width are said before any checkpoint loads
    sae.place_syntax(args.place)
    config = sae.SAEConfig(width=args.width, k=args.k, steps=args.steps, seed=args.seed)
    session = Session.open(args.session or out / "session", create=True)
    data = open_data(args.data, args.cameras, args.quiet)
    model = load_model(session, args.ckpt, args.tokenizer, args.device, args.dtype)
    frames = open_frames(data, model)
    _on_ray(args, session.root, [args.ckpt], data)  # the cluster fills the session's records
    acts = sae.collect(
        model, frames, session, args.place, _episodes(args.episodes), _spec(args), progress=not args.quiet
    )
    trained, report = sae.analyse(model, frames, acts, config)
    sae.save(out, trained, acts.place, report)
    fm = report["fm_loss"]
    print(
        f"{report['place']}: {report['tokens']['train']} training tokens of dim {report['dim']}, variance explained "
        f"{report['variance_explained']['test']:.3f} on held-out episodes, flow-matching loss {fm['clean']:.4f} "
        f"-> {fm['sae']:.4f} with the SAE ({fm['mean_ablation']:.4f} mean-ablated), "
        f"{report['dead']['training']} dead features of {config.width}"
    )
    for label, sentence in report["missing"].items():
        print(f"{label} correlations left out: {sentence}")
    print(f"wrote {out / sae.REPORT_FILE} and {out / sae.SAE_FILE}")
    return 0


@_sets_threads
def cmd_headscan(args) -> int:
    from probes import headscan

    if args.top_k is not None and args.closed_loop_episodes is None:
        raise UserError("--top-k and --closed-loop-episodes go together: pass both, or neither")
    if args.closed_loop_episodes is not None and args.closed_loop_cells != "groups" and args.top_k is None:
        raise UserError(f"--closed-loop-cells {args.closed_loop_cells} rolls out the top heads: pass --top-k")
    if args.ray is not None:
        from probes.cluster import check_address

        check_address(args.ray)  # a bad address before the model loads
    session = Session.open(args.session or Path(args.out) / "session", create=True)
    data = open_data(args.data, args.cameras, args.quiet)
    model = load_model(session, args.ckpt, args.tokenizer, args.device, args.dtype)
    frames = open_frames(data, model)
    result = headscan.scan(
        model, frames, session, episodes=_episodes(args.episodes), mode=args.mode, stride=args.stride,
        seed=args.seed, num_steps=args.num_steps, reference_episodes=_episodes(args.reference_episodes),
        batch_size=args.batch_size, workers=args.workers, ray_address=args.ray,
    )  # fmt: skip
    if args.closed_loop_episodes is not None:
        result["closed_loop"] = headscan.closed_loop(
            model, frames, result, session=session, episodes=args.closed_loop_episodes, top_k=args.top_k,
            cells=args.closed_loop_cells, max_steps=args.max_steps, workers=args.workers, ray_address=args.ray,
        )  # fmt: skip
    paths = headscan.write(result, args.out)
    top, t = result["rows"][0], result["timing"]
    (lo, hi), mean = top["to_original"]["ci95"], top["to_original"]["mean"]
    print(
        f"{len(result['rows'])} heads ({args.mode}) on {result['frames']} frames, {t['cells_computed']} cells "
        f"computed, {t['cells_cached']} read back; largest change: layer {top['layer']} head {top['head']} "
        f"({top['group']}) {mean:.4f} [{lo:.4f}, {hi:.4f}] to the original chunk"
    )
    print(f"wrote {paths[0]} and {paths[1]}")
    return 0


@_sets_threads
def cmd_attribute(args) -> int:
    from probes import attribution as attr

    target = attr.Target(attr.parse_steps(args.steps), attr.parse_dims(args.dims), args.reduce)
    data = open_data(args.data, args.cameras, True)
    model = load_model(None, args.ckpt, args.tokenizer, args.device, args.dtype)
    frames = open_frames(data, model)
    if args.episode not in frames.episodes:
        raise UserError(
            f"--episode {args.episode} is out of range: the dataset has episodes {frames.episodes}"
        )
    result = attr.attribute_frames(
        model, frames, args.episode, [args.frame], target, args.method, ig_steps=args.ig_steps,
        mode=args.mode, step=args.t_step, seed=args.seed, sanity=args.sanity,
    )  # fmt: skip
    attr.write_outputs(
        result, attr.frame_observation(frames, args.episode, [args.frame]).images, Path(args.out)
    )
    row = result["frames"][0]
    print(", ".join(f"{k} {v:+.4g}" for k, v in row["totals"].items()))
    if "completeness_error" in row:
        gap = row["target"] - row["baseline_target"]
        print(
            f"completeness: sum {row['attribution_sum']:+.4g}, target gap {gap:+.4g}, "
            f"error {row['completeness_error']:.2%}"
        )
    if "randomisation" in result:
        r = result["randomisation"]
        print(f"model randomisation: Spearman {r['random']:.3f} vs {r['control']:.3f} under other noise")
    print(f"wrote {args.out}/attribution.json and the overlays")
    return 0


def _attribute_parser(sub) -> None:
    from probes.attribution import DEFAULT_IG_STEPS, METHODS, MODES, REDUCES

    p = sub.add_parser(
        "attribute", help="attribute part of a frame's action chunk to image patches, tokens, state"
    )
    p.add_argument("--ckpt", required=True, type=existing_path, help="checkpoint (.safetensors, demo:NAME)")
    add_tokenizer_argument(p)
    p.add_argument("--data", required=True, type=dataset_path, help="LeRobot dataset (v3.0 or v2.1)")
    add_cameras_argument(p)
    p.add_argument("--episode", required=True, type=non_negative_int)
    p.add_argument("--frame", required=True, type=non_negative_int)
    p.add_argument("--steps", help="horizon range A:B of the chunk (default: all of it)")
    p.add_argument("--dims", help="action dims, e.g. 0,1,2 (default: every dim of the dataset's actions)")
    p.add_argument("--reduce", choices=REDUCES, default="sum", help="scalar of the slice: its sum or L2 norm")
    p.add_argument("--method", choices=METHODS, default="ig")
    p.add_argument(
        "--ig-steps", type=positive_int, default=DEFAULT_IG_STEPS, help="integrated-gradients nodes"
    )
    p.add_argument(
        "--mode", choices=MODES, default="sample", help="the whole Euler loop, or one denoise step"
    )
    p.add_argument("--t-step", type=non_negative_int, default=0, help="the step of --mode step (0: t=1)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="noise seed (per episode and frame)")
    p.add_argument("--sanity", action="store_true", help="add the model-randomisation check")
    p.add_argument("--out", required=True, type=output_folder, help="output folder")
    _threads(p)
    add_device_arguments(p)
    p.set_defaults(func=cmd_attribute)


def _report_sections(rep) -> None:
    """The report's head scan, attribution and SAE flags ("off" leaves a section out)."""
    from probes.attribution import DEFAULT_IG_STEPS, METHODS
    from probes.attribution import MODES as ATTRIBUTION_MODES
    from probes.headscan import MODES
    from probes.report import HEADSCAN_STRIDE, SAE_DEFAULTS

    rep.add_argument(
        "--headscan", choices=(*MODES, "off"), default="zero", help="knockout of the head scan (default zero)"
    )
    rep.add_argument(
        "--headscan-stride", type=positive_int, help=f"scan every STRIDE-th frame (default {HEADSCAN_STRIDE})"
    )
    rep.add_argument("--headscan-top-k", type=positive_int, help="closed loop: the K heads of largest effect")
    rep.add_argument("--headscan-scenes", type=positive_int, help="closed loop: scenes per task (with top-k)")
    rep.add_argument("--attribution", choices=(*METHODS, "off"), default="ig", help="method (default ig)")
    rep.add_argument(
        "--attribution-frames", help="frames of the keyframe episode, e.g. 10,40 (default: its middle frame)"
    )
    rep.add_argument(
        "--attribution-mode",
        choices=ATTRIBUTION_MODES,
        help="one denoise step, x0 at t=1 (step, the default: cheap and complete at 32 IG nodes) or the "
        "whole Euler loop (sample: the executed chunk; 128 nodes were needed for 1%% completeness on the demo)",
    )
    rep.add_argument(
        "--attribution-ig-steps", type=positive_int, help=f"IG nodes (default {DEFAULT_IG_STEPS})"
    )
    rep.add_argument(
        "--sae-place", default="skill", help="skill (default), skill.L, expert.L.residual, or off"
    )
    sae_flags = (("width", "dictionary size"), ("k", "active features per token"), ("steps", "Adam steps"))
    for name, what in sae_flags:
        rep.add_argument(f"--sae-{name}", type=positive_int, help=f"{what} (default {SAE_DEFAULTS[name]})")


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
    _report_sections(rep)
    rep.set_defaults(func=cmd_report)
    ext = sub.add_parser("extract", help="cache the extraction of a checkpoint over a dataset in a session")
    _common(ext)
    ext.add_argument("--session", required=True, type=output_folder)
    ext.set_defaults(func=cmd_extract)
    sae = sub.add_parser("sae", help="train a TopK sparse autoencoder on a place and report its features")
    _common(sae)
    sae.add_argument(
        "--place",
        default="skill",
        help="skill (the skill heads' outputs pooled over the action queries, last guided layer), skill.L, "
        "or expert.L.residual (the residual stream after expert layer L, per action query)",
    )
    sae.add_argument("--k", type=positive_int, default=8, help="active features per token (TopK)")
    sae.add_argument("--width", type=positive_int, default=128, help="dictionary size")
    sae.add_argument("--steps", type=positive_int, default=2000, help="Adam steps (batches of 256 tokens)")
    sae.add_argument(
        "--out", required=True, type=output_folder, help="folder for sae.json and sae.safetensors"
    )
    sae.add_argument(
        "--session", type=output_folder, help="session folder for the cache (default OUT/session)"
    )
    sae.set_defaults(func=cmd_sae)
    hs = sub.add_parser("headscan", help="knock out every expert head and head group; rank them by effect")
    hs.add_argument("--ckpt", required=True, type=existing_path, help="checkpoint (.safetensors, demo:NAME)")
    add_tokenizer_argument(hs)
    hs.add_argument("--data", required=True, type=dataset_path, help="LeRobot dataset (v3.0 or v2.1)")
    add_cameras_argument(hs)
    hs.add_argument("--episodes", help="episodes to scan: 0,1,2 or 0..9 (default: all)")
    hs.add_argument(
        "--mode",
        choices=("zero", "mean", "pi0"),
        default="zero",
        help="a knocked head outputs 0, its mean over --reference-episodes, or (pi0) its factor branch is off",
    )
    hs.add_argument("--reference-episodes", help="mode mean: the episodes it averages (default: --episodes)")
    hs.add_argument("--stride", type=positive_int, default=1, help="scan every STRIDE-th frame")
    hs.add_argument("--seed", type=non_negative_int, default=0, help="noise seed (per episode and frame)")
    hs.add_argument("--batch-size", type=positive_int, default=8)
    hs.add_argument("--num-steps", type=positive_int, help="denoising steps (default: the checkpoint's)")
    hs.add_argument("--top-k", type=positive_int, help="roll out the K heads of largest open-loop effect")
    hs.add_argument("--closed-loop-episodes", type=positive_int, help="scenes per task of the closed loop")
    hs.add_argument("--max-steps", type=positive_int, help="closed loop: env steps per episode")
    hs.add_argument(
        "--closed-loop-cells",
        choices=("top", "groups", "both"),
        default="top",
        help="closed loop: the --top-k heads, the head groups (object/skill/depth/free), or both",
    )
    hs.add_argument(
        "--workers",
        type=non_negative_int,
        default=2,
        help="local worker processes for the scan's cells and the closed-loop arms (0: this process)",
    )
    hs.add_argument("--ray", metavar="ADDRESS", help="run them as Ray tasks (HOST:PORT, auto or local)")
    hs.add_argument("--out", required=True, type=output_folder, help="for headscan.json and headscan.png")
    hs.add_argument("--session", type=output_folder, help="session folder (default OUT/session)")
    hs.add_argument("--quiet", action="store_true", help="no dataset mapping printout")
    _threads(hs)
    add_device_arguments(hs)
    hs.set_defaults(func=cmd_headscan)
    _attribute_parser(sub)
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
    test = slope_test(rows)
    print(test["verdict"])
    if test["slope"] is not None:
        print(f"lowest vs highest quality: {test['lowest_vs_highest']['power']}")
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
