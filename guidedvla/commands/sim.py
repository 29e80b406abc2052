"""`guidedvla sim`: look at the built-in suite (`sim tasks`: suites, tasks, skills and knobs; `sim preview`: one
picture grid per perturbation knob)."""

from __future__ import annotations

import argparse

from guidedvla.cli import output_folder


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the built-in Meta-World suite: preview perturbations")
    sim_sub = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    tasks = sim_sub.add_parser(
        "tasks", help="list suites, tasks (with their factors and phases), skills, knobs"
    )
    tasks.set_defaults(func=run_tasks)
    prev = sim_sub.add_parser("preview", help="write one picture grid per perturbation knob")
    prev.add_argument("--out", required=True, type=output_folder, help="folder for <knob>.png grids")
    prev.add_argument("--task", default="pick-place", help="suite task to show (default pick-place)")
    prev.add_argument("--seeds", default="0,1", help="comma-separated seeds, one column pair each")
    prev.add_argument("--knobs", help="comma-separated knobs (default: all)")
    prev.set_defaults(func=run_preview)
    p.set_defaults(func=lambda _args: p.print_help() or 1)


def run_tasks(args: argparse.Namespace) -> int:
    from guidedvla.sim.perturb import KNOBS, MAX_LEVEL
    from guidedvla.sim.tasks import SKILLS, SUITES, TASKS

    for name, members in SUITES.items():
        print(f"suite {name}: {', '.join(members)}")
    for task in TASKS.values():
        print(
            f"  {task.name:<22} {task.env:<26} factors={','.join(task.factors):<14} {' > '.join(task.phase_order)}"
        )
    print(f"skills (id order): {', '.join(SKILLS)}")
    print(f"knobs (levels 1-{MAX_LEVEL}): {', '.join(KNOBS)}")
    return 0


def run_preview(args: argparse.Namespace) -> int:
    from guidedvla.errors import UserError
    from guidedvla.sim.perturb import KNOBS
    from guidedvla.sim.preview import preview
    from guidedvla.sim.tasks import resolve_tasks

    task = resolve_tasks(tasks=args.task)[0].name
    knobs = [k.strip() for k in args.knobs.split(",")] if args.knobs else list(KNOBS)
    unknown = [k for k in knobs if k not in KNOBS]
    if unknown:
        raise UserError(f"--knobs {unknown} unknown; choose from {', '.join(KNOBS)}")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        raise UserError(f"--seeds {args.seeds!r} must be comma-separated integers") from None
    for path in preview(args.out, task=task, seeds=seeds, knobs=knobs):
        print(path)
    return 0
