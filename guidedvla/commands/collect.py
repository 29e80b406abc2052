"""`guidedvla collect`: scripted-expert episodes of the built-in suite into a LeRobot v3 dataset."""

from __future__ import annotations

import argparse

from guidedvla.cli import non_negative_int, output_folder, positive_int


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("collect", help="collect expert episodes of suite tasks into a LeRobot v3 dataset")
    p.add_argument("--suite", help="a named suite: mt8, grounding, multistage, geometry")
    p.add_argument("--tasks", help="comma-separated suite tasks, e.g. pick-place,drawer-open")
    p.add_argument("--episodes", type=positive_int, required=True, help="successful episodes per task")
    p.add_argument(
        "--out", type=output_folder, required=True, help="dataset folder (created, or resumed if it exists)"
    )
    p.add_argument(
        "--perturb",
        help="conditions cycled over episodes, comma-separated: knob[:level][+knob[:level]] (e.g. camera:1,lighting:2)",
    )
    p.add_argument("--seed", type=non_negative_int, default=0, help="episode j uses seed SEED+j (default 0)")
    p.add_argument("--workers", type=positive_int, default=2, help="simulation processes (default 2)")
    p.add_argument("--max-steps", type=positive_int, help="episode horizon (default: the task's)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from guidedvla.sim.collect import collect
    from guidedvla.sim.perturb import NONE, parse_conditions
    from guidedvla.sim.tasks import resolve_tasks

    tasks = resolve_tasks(args.suite, args.tasks)
    conditions = parse_conditions(args.perturb, all_levels_for_bare=False) or [NONE]
    report = collect(
        tasks,
        args.episodes,
        args.out,
        conditions=conditions,
        seed=args.seed,
        workers=args.workers,
        max_steps=args.max_steps,
    )
    print(
        f"{args.out}: wrote {report.written} episodes ({report.frames} frames), kept {report.skipped} already "
        f"there, dropped {report.failed} failed expert episodes"
    )
    for task, missing in report.short.items():
        print(f"warning: {task} is {missing} episodes short: its expert failed too often")
    return 0
