"""`guidedvla eval`: closed-loop success of a checkpoint on the built-in suite, per task and perturbation."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="closed-loop evaluation of a checkpoint on suite tasks")
    p.add_argument("--ckpt", required=True, help="checkpoint written by `guidedvla train`")
    p.add_argument("--suite", help="a named suite: mt8, grounding, multistage, geometry")
    p.add_argument("--tasks", help="comma-separated suite tasks")
    p.add_argument(
        "--perturb",
        help="conditions besides the plain one, comma-separated: knob[:level][+...]; a bare knob runs levels 1-3",
    )
    p.add_argument("--episodes", type=int, default=10, help="episodes per task and condition (default 10)")
    p.add_argument("--out", required=True, help="results JSON (written atomically)")
    p.add_argument(
        "--replan-every",
        type=int,
        help="execute this many actions of each chunk before replanning (default 2)",
    )
    p.add_argument(
        "--workers",
        type=int,
        help="env processes, batched into one policy call (default 8; each holds about 0.6 GB)",
    )
    p.add_argument("--seed", type=int, help="episode i uses seed SEED+i (default 100000)")
    p.add_argument("--max-steps", type=int, help="episode horizon (default: the task's)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from guidedvla import rollout
    from guidedvla.errors import UserError
    from guidedvla.sim.perturb import NONE, parse_conditions
    from guidedvla.sim.tasks import resolve_tasks

    replan_every = rollout.DEFAULT_REPLAN_EVERY if args.replan_every is None else args.replan_every
    workers = rollout.DEFAULT_EVAL_WORKERS if args.workers is None else args.workers
    if args.episodes < 1 or replan_every < 1 or workers < 1:
        raise UserError("--episodes, --replan-every and --workers must be at least 1")
    tasks = resolve_tasks(args.suite, args.tasks)
    conditions = [NONE] + parse_conditions(args.perturb, all_levels_for_bare=True)
    policy, processor = rollout.load_policy(args.ckpt)
    result = rollout.evaluate(
        policy,
        processor,
        tasks,
        list(dict.fromkeys(conditions)),
        args.episodes,
        seed=rollout.DEFAULT_EVAL_SEED if args.seed is None else args.seed,
        replan_every=replan_every,
        workers=workers,
        max_steps=args.max_steps,
    )
    result.config["ckpt"] = str(args.ckpt)
    result.write(args.out)
    print(result.table())
    t = result.timing
    print(
        f"{t['policy_steps']} env steps in {t['wall_s']:.1f} s ({t['steps_per_s']:.1f} steps/s); "
        f"policy {t['policy_s']:.1f} s, env {t['env_wait_s']:.1f} s; results in {args.out}"
    )
    return 0
