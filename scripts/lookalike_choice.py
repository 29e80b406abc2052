"""Which puck does a policy go for? For the look-alike tasks (pick-place, push: the instruction names the target
puck's colour, two pucks of other colours stand near it), roll a checkpoint out in closed loop and record the
hand's closest approach (in the table plane) to the target and to each look-alike.

    .venv/bin/python scripts/lookalike_choice.py demo:pi0 --task pick-place --episodes 10

One line per episode, then the count of episodes whose closest approach was to the target. Seeds are the
eval's (100000 + i), so the episodes are the same scenes as `guidedvla eval`'s.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from guidedvla.demo import resolve
from guidedvla.rollout import DEFAULT_EVAL_SEED, DEFAULT_REPLAN_EVERY, load_policy
from guidedvla.sim.env import SuiteEnv
from guidedvla.sim.perturb import NONE
from guidedvla.sim.tasks import TASKS


def closest_approach(policy, processor, env: SuiteEnv, seed: int, replan_every: int) -> tuple[bool, dict]:
    """(success, {body: closest hand distance in metres}) for one closed-loop episode."""
    frame = env.reset(seed)
    bodies = ["obj"] + [f"lookalike{i}" for i in range(env.task.lookalikes)]
    closest = dict.fromkeys(bodies, np.inf)
    steps, success = 0, False
    while steps < env.task.max_steps and not success:
        with torch.no_grad():
            chunk = policy.sample_actions(processor.env_observation([frame], [env.instruction]))
        for action in processor.env_action(chunk)[0, :replan_every]:
            _, success = env.step(action, observe=False)
            steps += 1
            for b in bodies:
                d = float(np.linalg.norm(env.obs[:2] - env.data.body(b).xpos[:2]))
                closest[b] = min(closest[b], d)
            if success or steps >= env.task.max_steps:
                break
        frame = env.observe()
    return success, closest


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("ckpt", help="checkpoint (.safetensors) or demo:pi0 / demo:guidedvla")
    p.add_argument("--task", default="pick-place", choices=[t for t, s in TASKS.items() if s.lookalikes])
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--replan-every", type=int, default=DEFAULT_REPLAN_EVERY)
    p.add_argument("--seed", type=int, default=DEFAULT_EVAL_SEED)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    policy, processor = load_policy(resolve(args.ckpt))
    env = SuiteEnv(args.task, NONE, annotations=False)
    to_target = failures = failures_elsewhere = 0
    try:
        for i in range(args.episodes):
            success, closest = closest_approach(policy, processor, env, args.seed + i, args.replan_every)
            nearest = min(closest, key=closest.get)
            to_target += nearest == "obj"
            failures += not success
            failures_elsewhere += (not success) and nearest != "obj"
            dists = " ".join(f"{b}={d:.3f}" for b, d in closest.items())
            print(
                f"seed {args.seed + i}: {'success' if success else 'fail   '} nearest={nearest:10s} {dists}"
            )
    finally:
        env.close()
    print(
        f"{args.task}: closest to the named puck in {to_target}/{args.episodes} episodes; "
        f"{failures_elsewhere} of the {failures} failures went closest to a look-alike"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
