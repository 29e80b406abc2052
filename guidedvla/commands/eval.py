"""`guidedvla eval`: closed-loop success of a checkpoint on the built-in suite, per task and perturbation."""

from __future__ import annotations

import argparse

from guidedvla.cli import (
    add_device_arguments,
    add_tokenizer_argument,
    existing_path,
    non_negative_int,
    output_file,
    positive_int,
)
from guidedvla.config import INTERVENTIONS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="closed-loop evaluation of a checkpoint on suite tasks")
    p.add_argument(
        "--ckpt",
        required=True,
        type=existing_path,
        help="checkpoint written by `guidedvla train`, or demo:NAME",
    )
    add_tokenizer_argument(p)
    p.add_argument("--suite", help="a named suite: mt8, grounding, multistage, geometry")
    p.add_argument("--tasks", help="comma-separated suite tasks")
    p.add_argument(
        "--perturb",
        help="conditions besides the plain one, comma-separated: knob[:level][+...]; a bare knob runs levels 1-3",
    )
    p.add_argument(
        "--episodes", type=positive_int, default=10, help="episodes per task and condition (default 10)"
    )
    p.add_argument("--out", required=True, type=output_file, help="results JSON (written atomically)")
    p.add_argument(
        "--replan-every",
        type=positive_int,
        help="execute this many actions of each chunk before replanning (default 2)",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        help="env processes, batched into one policy call (default 8; each holds about 0.6 GB)",
    )
    p.add_argument("--seed", type=non_negative_int, help="episode i uses seed SEED+i (default 100000)")
    p.add_argument("--max-steps", type=positive_int, help="episode horizon (default: the task's)")
    p.add_argument(
        "--noise-seed",
        type=non_negative_int,
        default=0,
        help="chunk j of the scene with seed s starts from the flow noise frame_noise(NOISE_SEED, s, j), so two "
        "evaluations with the same seeds meet the same noise on the same scene (`guidedvla compare`; default 0)",
    )
    p.add_argument(
        "--intervene",
        metavar="SPEC",
        help="roll the model out under an intervention (a positive control; compare with the plain run): "
        + "; ".join(f"{k}: {v}" for k, v in INTERVENTIONS.items())
        + "; several joined by +",
    )
    add_device_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from guidedvla import rollout
    from guidedvla.sim.perturb import NONE, parse_conditions
    from guidedvla.sim.tasks import resolve_tasks

    tasks = resolve_tasks(args.suite, args.tasks)
    conditions = [NONE] + parse_conditions(args.perturb, all_levels_for_bare=True)
    policy, processor = rollout.load_policy(args.ckpt, args.tokenizer, args.device, args.dtype)
    if args.intervene:
        policy = rollout.InterventionPolicy(policy, rollout.parse_intervention(args.intervene, policy))
    result = rollout.evaluate(
        policy,
        processor,
        tasks,
        list(dict.fromkeys(conditions)),
        args.episodes,
        seed=rollout.DEFAULT_EVAL_SEED if args.seed is None else args.seed,
        replan_every=rollout.DEFAULT_REPLAN_EVERY if args.replan_every is None else args.replan_every,
        workers=rollout.DEFAULT_EVAL_WORKERS if args.workers is None else args.workers,
        max_steps=args.max_steps,
        noise_seed=args.noise_seed,
    )
    result.config.update(ckpt=str(args.ckpt), device=args.device, dtype=args.dtype)
    if args.intervene:
        result.config["intervene"] = args.intervene
    result.write(args.out)
    print(result.table())
    t = result.timing
    print(
        f"{t['policy_steps']} env steps in {t['wall_s']:.1f} s ({t['steps_per_s']:.1f} steps/s); "
        f"policy {t['policy_s']:.1f} s, env {t['env_wait_s']:.1f} s; results in {args.out}"
    )
    return 0
