"""Closed-loop evaluation on the built-in suite: any policy with pi0's `sample_actions` interface.

The loop: worker processes each hold one `SuiteEnv`; the parent batches the current frames of a group of running
episodes through the checkpoint's `guidedvla.processor.Processor` into one `Observation`, calls
`policy.sample_actions` once, turns the normalised chunk [B, horizon, 32] back into env actions [B, horizon, 4],
and sends each worker the first `replan_every` of them: every running episode in one batch, in lockstep. With
`overlap` the workers form two groups that take turns: while one group executes its chunk, the parent runs the
other's policy call, so the envs and the policy work at the same time, in batches of half the size. On this 2-core
machine under load it was slower (`benchmarks/bench_eval.py`: 0.89x the lockstep loop's env steps/s, policy
calls at batch 4 cost 80% of batch 8's), so it is off by default; it is for machines with cores to spare.
Workers render only at replanning points (the policy sees no other frame), and no depth or masks.

Episode i of a task uses seed `seed + i` under every condition, so conditions are compared on the same scenes.
Eval seeds start at 100000 by default, apart from collection's (0, 1, ...). With `noise_seed`, chunk j of the scene
with seed s is sampled from `guidedvla.noise.frame_noise(noise_seed, s, j)` whatever else runs beside it: two
evaluations with the same seeds (two checkpoints, a checkpoint and an intervention, two sweep levels) meet the
same flow noise on the same scene at the same replanning point (common random numbers), so their paired difference
(`guidedvla compare`) carries only what the policies do. Without it the noise comes from torch's global RNG.

A policy may define `on_batch(specs: list[EpisodeSpec])`; it is called before each `sample_actions` with the
episode of every batch row (one group's episodes, not every running one), and `on_episode_end(spec)` when an
episode ends. Real models ignore them; the expert-replay reference policy uses them to step its own copy of each
scene and to close it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from guidedvla.atomic import atomic_write_json
from guidedvla.data.annotate import MODEL_DIM
from guidedvla.demo import resolve
from guidedvla.errors import UserError
from guidedvla.noise import ROLLOUT_NOISE, frame_noise
from guidedvla.observation import Observation
from guidedvla.processor import Processor, saved_processor
from guidedvla.sim.env import SuiteEnv
from guidedvla.sim.perturb import NONE, Perturbation
from guidedvla.sim.tasks import TASKS, TaskSpec

DEFAULT_EVAL_SEED = 100_000
# Actions executed per 50-step chunk before replanning. On demo:pi0's first 80 scenes 5 gave 62.5%, 2 and 1 gave
# 70.0%; paired over 960 scenes of every variant, 2 vs 5 gains 2.6 points in domain (docs/results.md, "Actions
# per chunk"). 2 makes half of 1's policy calls.
DEFAULT_REPLAN_EVERY = 2
# Env processes. The parent batches a group's running episodes into one policy call, so more workers mean larger,
# cheaper-per-episode batches (benchmarks/bench_eval.py, tiny pi0 on 2 cores: 1.77x the env steps/s of 1 worker).
DEFAULT_EVAL_WORKERS = 8


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """One evaluation episode: which scene, under which condition."""

    index: int
    task: str
    condition: str
    seed: int


# --- env workers ---


class _EnvServer:
    """The worker side: one env at a time (rebuilt only when the task or the model's clutter changes)."""

    def __init__(self):
        self.env: SuiteEnv | None = None
        self.horizon = 0

    def reset(self, task: str, condition: str, seed: int, max_steps: int | None):
        t0 = time.perf_counter()
        perturbation = Perturbation.parse(condition)
        if self.env is not None and self.env.serves(task, perturbation):
            self.env.set_perturbation(perturbation)
        else:
            self.close()
            self.env = SuiteEnv(task, perturbation, annotations=False)
        self.horizon = max_steps or self.env.task.max_steps
        t1 = time.perf_counter()
        frame = self.env.reset(seed)
        return frame, self.env.instruction, t1 - t0, time.perf_counter() - t1

    def act(self, actions: np.ndarray, done_steps: int):
        """Execute actions until the chunk ends, the task is solved or time is up; render only the last state."""
        t0, success, steps = time.perf_counter(), False, 0
        for action in actions:
            _, success = self.env.step(action, observe=False)
            steps += 1
            if success or done_steps + steps >= self.horizon:
                break
        frame = self.env.observe()
        return frame, success, done_steps + steps >= self.horizon, steps, time.perf_counter() - t0

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None


def _env_worker(conn) -> None:
    """A worker process: answers ("reset", ...) and ("act", ...) with ("ok", result) or ("error", traceback)."""
    server = _EnvServer()
    conn.send(("ok", None))  # imports done
    try:
        while (msg := conn.recv())[0] != "close":
            try:
                conn.send(("ok", getattr(server, msg[0])(*msg[1:])))
            except Exception:
                conn.send(("error", traceback.format_exc()))
    finally:
        server.close()
        conn.close()


class _EnvPool:
    """`workers` env processes (spawned: each gets its own EGL context), driven by the parent (in two groups
    that take turns, or in lockstep)."""

    def __init__(self, workers: int):
        ctx = multiprocessing.get_context("spawn")
        self.conns, self.procs = [], []
        for _ in range(workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_env_worker, args=(child,), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
        for w in range(workers):
            self.recv(w)

    def send(self, w: int, *msg) -> None:
        self.conns[w].send(msg)

    def recv(self, w: int):
        status, payload = self.conns[w].recv()
        if status == "error":
            raise RuntimeError(f"env worker {w} failed:\n{payload}")
        return payload

    def close(self) -> None:
        for conn in self.conns:
            with contextlib.suppress(BrokenPipeError, OSError):  # the worker already died
                conn.send(("close",))
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()


# --- results ---


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% for the default z)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclasses.dataclass
class EvalResult:
    """Every episode's outcome, success per (task, condition) with Wilson 95% intervals, and where time went."""

    episodes: list[dict]
    config: dict
    timing: dict

    def summary(self) -> list[dict]:
        groups: dict[tuple[str, str], list[bool]] = {}
        for ep in self.episodes:
            groups.setdefault((ep["task"], ep["condition"]), []).append(ep["success"])
        for ep in self.episodes:
            groups.setdefault(("all", ep["condition"]), []).append(ep["success"])
        rows = []
        for (task, condition), outcomes in groups.items():
            k, n = sum(outcomes), len(outcomes)
            lo, hi = wilson_interval(k, n)
            rows.append(
                {
                    "task": task,
                    "condition": condition,
                    "successes": k,
                    "episodes": n,
                    "rate": k / n,
                    "ci95": [lo, hi],
                }
            )
        return rows

    def success_rate(self, task: str = "all", condition: str = "none") -> float:
        return next(r["rate"] for r in self.summary() if r["task"] == task and r["condition"] == condition)

    def table(self) -> str:
        rows = self.summary()
        conditions = list(dict.fromkeys(r["condition"] for r in rows))
        tasks = list(dict.fromkeys(r["task"] for r in rows))
        cell = {(r["task"], r["condition"]): r for r in rows}
        width = max(len(t) for t in tasks) + 2
        col = max(18, *(len(c) + 2 for c in conditions))
        lines = ["task".ljust(width) + "".join(c.rjust(col) for c in conditions)]
        for task in tasks:
            parts = []
            for c in conditions:
                r = cell.get((task, c))
                parts.append(
                    (f"{r['rate']:.2f} [{r['ci95'][0]:.2f},{r['ci95'][1]:.2f}]" if r else "-").rjust(col)
                )
            lines.append(task.ljust(width) + "".join(parts))
        return "\n".join(lines)

    def to_json(self) -> dict:
        return {
            "config": self.config,
            "summary": self.summary(),
            "episodes": self.episodes,
            "timing": self.timing,
        }

    def write(self, path: str | Path) -> None:
        """Write the JSON atomically: a reader or a crash sees the old file or the new one, never half."""
        atomic_write_json(path, self.to_json())


# --- the loop ---


def evaluate(
    policy,
    processor: Processor,
    tasks: Sequence[TaskSpec | str],
    conditions: Sequence[Perturbation] = (NONE,),
    episodes: int = 10,
    *,
    seed: int = DEFAULT_EVAL_SEED,
    replan_every: int = DEFAULT_REPLAN_EVERY,
    workers: int = DEFAULT_EVAL_WORKERS,
    max_steps: int | None = None,
    progress: bool = True,
    on_episode: Callable[[int, int], None] | None = None,
    noise_seed: int | None = None,
    overlap: bool = False,
) -> EvalResult:
    """Run `episodes` closed-loop episodes per task and condition; returns every outcome and the summary.

    `noise_seed`: the flow noise of each chunk from `frame_noise(noise_seed, scene seed, chunk)`, given to
    `policy.sample_actions(obs, noise=...)` (the policy needs pi0's `config.action_horizon` / `action_dim`);
    None: the policy draws its own. `overlap`: two groups of env workers take turns, one executing its chunk while
    the other's policy call runs (False: every running episode in one batch, in lockstep); episodes are batched
    differently, so actions agree with the lockstep loop's to float32 rounding.

    `on_episode(done, total)` is called after each finished episode (a caller's progress; it may raise to stop
    the evaluation, which then closes its env workers and lets the exception through)."""
    check_suite_fit(processor)
    tasks = [TASKS[t] if isinstance(t, str) else t for t in tasks]
    conditions = list(conditions) or [NONE]
    # task-major, so a worker's env serves consecutive conditions without a rebuild
    specs = [
        EpisodeSpec(i, t.name, c.name, seed + j)
        for i, (t, c, j) in enumerate((t, c, j) for t in tasks for c in conditions for j in range(episodes))
    ]
    queue = list(reversed(specs))
    started = time.perf_counter()
    pool = _EnvPool(max(1, min(workers, len(specs))))
    startup = time.perf_counter() - started
    slots: list[dict | None] = [None] * len(pool.conns)
    results: list[dict] = []
    timing = {
        "policy_s": 0.0,
        "processor_s": 0.0,
        "env_wait_s": 0.0,
        "env_step_s": 0.0,
        "env_reset_s": 0.0,
        "env_build_s": 0.0,
    }
    policy_steps = chunks = reported = 0
    # with overlap, the workers form two groups: while one group's envs execute their chunk, the parent reads the
    # other's frames and runs its policy call, so env stepping and the policy share the machine instead of
    # taking turns; without it (or with one worker) every running episode is one batch, in lockstep
    n = len(pool.conns)
    groups = [list(range(g, n, 2)) for g in range(2)] if overlap and n > 1 else [list(range(n))]
    in_flight: list[list[int]] = [[] for _ in groups]  # each group's workers executing a chunk
    bar = tqdm(total=len(specs), disable=not progress, unit="ep")
    try:
        while queue or any(slots):
            for g, members in enumerate(groups):
                t0 = time.perf_counter()
                for w in in_flight[g]:
                    frame, success, out_of_time, steps, step_s = pool.recv(w)
                    slot = slots[w]
                    slot["steps"] += steps
                    slot["frame"] = frame
                    policy_steps += steps
                    timing["env_step_s"] += step_s
                    if success or out_of_time:
                        spec = slot["spec"]
                        results.append(
                            {
                                "index": spec.index,
                                "task": spec.task,
                                "condition": spec.condition,
                                "seed": spec.seed,
                                "instruction": slot["instruction"],
                                "success": bool(success),
                                "steps": slot["steps"],
                            }
                        )
                        slots[w] = None
                        bar.update(1)
                        if hasattr(policy, "on_episode_end"):
                            policy.on_episode_end(spec)
                in_flight[g] = []
                timing["env_wait_s"] += time.perf_counter() - t0
                # after the group's answers are read (in lockstep: every worker's), so a callback that stops the
                # loop leaves no worker of it mid-send
                while on_episode is not None and reported < len(results):
                    reported += 1
                    on_episode(reported, len(specs))

                # free slots, as many as there are episodes left (several can free up in one round)
                idle = [w for w in members if slots[w] is None][: len(queue)]
                for w in idle:
                    spec = queue.pop()
                    pool.send(w, "reset", spec.task, spec.condition, spec.seed, max_steps)
                    slots[w] = {"spec": spec, "steps": 0, "chunks": 0}
                t0 = time.perf_counter()
                for w in idle:
                    frame, instruction, build_s, reset_s = pool.recv(w)
                    slots[w].update(frame=frame, instruction=instruction)
                    timing["env_build_s"] += build_s
                    timing["env_reset_s"] += reset_s
                timing["env_wait_s"] += time.perf_counter() - t0

                active = [w for w in members if slots[w] is not None]
                if not active:
                    continue
                t0 = time.perf_counter()
                obs = processor.env_observation(
                    [slots[w]["frame"] for w in active], [slots[w]["instruction"] for w in active]
                )
                noise = {}
                if noise_seed is not None:
                    cfg = policy.config
                    noise["noise"] = torch.stack(
                        [
                            frame_noise(
                                noise_seed, slots[w]["spec"].seed, slots[w]["chunks"], cfg.action_horizon,
                                cfg.action_dim,
                            )
                            for w in active
                        ]
                    )  # fmt: skip
                for w in active:
                    slots[w]["chunks"] += 1
                t1 = time.perf_counter()
                if hasattr(policy, "on_batch"):
                    policy.on_batch([slots[w]["spec"] for w in active])
                with torch.no_grad():
                    chunk = policy.sample_actions(obs, **noise)  # the model moves it to its device
                t2 = time.perf_counter()
                states = np.stack([slots[w]["frame"].state for w in active])  # delta actions are added to it
                actions = processor.env_action(chunk, states)[:, :replan_every]
                timing["processor_s"] += (t1 - t0) + (time.perf_counter() - t2)
                timing["policy_s"] += t2 - t1
                chunks += 1
                for row, w in enumerate(active):
                    pool.send(w, "act", actions[row], slots[w]["steps"])
                in_flight[g] = active
    finally:
        bar.close()
        pool.close()
    wall = time.perf_counter() - started
    timing.update(
        wall_s=wall,
        startup_s=startup,
        policy_steps=policy_steps,
        policy_calls=chunks,
        steps_per_s=policy_steps / (wall - startup),  # after the workers' start-up (spawn + imports)
    )
    config = {
        "tasks": [t.name for t in tasks],
        "conditions": [c.name for c in conditions],
        "episodes": episodes,
        "seed": seed,
        "replan_every": replan_every,
        "workers": len(pool.conns),
        "max_steps": max_steps,
        "overlap": len(groups) > 1,
        **({} if noise_seed is None else {"noise": ROLLOUT_NOISE, "noise_seed": noise_seed}),
    }
    return EvalResult(sorted(results, key=lambda r: r["index"]), config, timing)


# --- interventions -------------------------------------------------------------------------------------------


def parse_intervention(text: str, model) -> list:
    """The interventions of `--intervene TEXT` (`INTERVENTIONS`, several joined by '+') for `model`; UserError
    naming what is wrong. Depth noise is mixed with statistics measured on each policy batch (the eval has no
    dataset), from a fixed seed."""
    from guidedvla.capture import ControlOff, MixDepth, ScaleHeads
    from guidedvla.config import INTERVENTIONS

    out = []
    for part in text.split("+"):
        name, _, value = part.strip().partition(":")
        if name == "zero" and value in ("object", "skill", "depth"):
            if not getattr(model.guidance, f"uses_{value}"):
                raise UserError(f"--intervene {part}: the checkpoint has no {value} heads")
            out.append(ScaleHeads(heads=value, scale=0.0, layers=model.guided_layers))
        elif name == "depth-noise":
            try:
                delta = float(value)
            except ValueError:
                delta = float("nan")
            if not 0.0 <= delta <= 1.0:
                raise UserError(f"--intervene {part}: the depth mix must be a number in [0, 1]")
            if not model.guidance.uses_depth:
                raise UserError(f"--intervene {part}: the checkpoint reads no depth")
            out.append(MixDepth(delta))
        elif name == "branch-off" and not value:
            if not model.guidance.enabled:
                raise UserError(f"--intervene {part}: the checkpoint has no factor branch")
            out.append(ControlOff())
        else:
            raise UserError(f"--intervene {part!r} is not one of {', '.join(INTERVENTIONS)}")
    return out


class InterventionPolicy(torch.nn.Module):
    """A model whose `sample_actions` always applies `intervene` (how an intervention is rolled out)."""

    def __init__(self, model, intervene: Sequence):
        super().__init__()
        self.model, self.intervene = model, list(intervene)

    def __getattr__(self, name: str):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(self.model, name)

    def sample_actions(self, obs, noise=None, num_steps=None, capture=None, intervene=()):
        return self.model.sample_actions(obs, noise, num_steps, capture, [*self.intervene, *intervene])


# --- reference policies ---


class ExpertReplayPolicy:
    """The scripted expert behind the `sample_actions` interface, as an upper bound and a check of the loop.

    It never sees the evaluated env: for each episode (told by `on_batch`) it builds its own copy of the scene
    from the same task, condition and seed, and steps that copy in lockstep with the evaluated env, `replan_every`
    expert actions per call. It checks that the observation's state matches its copy before acting, so a loop
    that executes other actions than it was given, reorders batch rows or breaks normalisation fails loudly.
    The chunk is normalised with the processor's action stats and padded by repeating the last action.
    """

    def __init__(self, processor: Processor, replan_every: int, horizon: int = 50, state_tol: float = 1e-3):
        self.processor, self.replan_every, self.horizon, self.state_tol = (
            processor,
            replan_every,
            horizon,
            state_tol,
        )
        self._copies: dict[int, tuple[SuiteEnv, object]] = {}
        self._rows: list[EpisodeSpec] = []

    def on_batch(self, specs: list[EpisodeSpec]) -> None:
        from guidedvla.sim.expert import BranchTracer, make_expert

        for spec in specs:
            if spec.index not in self._copies:
                env = SuiteEnv(spec.task, Perturbation.parse(spec.condition), render=False)
                env.reset(spec.seed)
                self._copies[spec.index] = (env, BranchTracer(make_expert(env.task)))
        self._rows = list(specs)

    def on_episode_end(self, spec: EpisodeSpec) -> None:
        self._copies.pop(spec.index)[0].close()

    def sample_actions(self, obs: Observation, **_) -> torch.Tensor:
        seen = self.processor.state_norm.unnormalize(obs.state.numpy())
        chunks = []
        for row, spec in enumerate(self._rows):
            env, tracer = self._copies[spec.index]
            if np.abs(seen[row] - env.state).max() > self.state_tol:
                raise RuntimeError(
                    f"episode {spec.index}: observed state {seen[row]} != expert copy {env.state}"
                )
            actions = []
            for _ in range(self.replan_every):
                action, _key = tracer.act(env.expert_obs())
                actions.append(np.clip(action, -1, 1))
                # step the copy with what the evaluated env will execute: the action after the round trip
                commanded = self.processor.action_norm.unnormalize(
                    self.processor.action_norm.normalize(actions[-1])
                )
                env.step(commanded, observe=False)
            actions += [actions[-1]] * (self.horizon - len(actions))
            chunks.append(self.processor.action_norm.normalize(np.stack(actions)))
        return torch.from_numpy(np.stack(chunks))

    def close(self) -> None:
        for env, _ in self._copies.values():
            env.close()
        self._copies.clear()


class RandomChunkPolicy(torch.nn.Module):
    """A tiny random-weights network with the `sample_actions` interface (a stand-in for throughput tests)."""

    def __init__(self, horizon: int = 50, num_views: int = 3):
        super().__init__()
        self.horizon = horizon
        self.encoder = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 14, stride=14), torch.nn.GELU())
        self.head = torch.nn.Linear(num_views * 8 * 64 + MODEL_DIM, horizon * MODEL_DIM)

    def sample_actions(self, obs: Observation, **_) -> torch.Tensor:
        B, V = obs.images.shape[:2]
        features = self.encoder(obs.images.flatten(0, 1)).reshape(B, -1)
        out = self.head(torch.cat([features, obs.state], dim=-1))
        return torch.tanh(out).reshape(B, self.horizon, MODEL_DIM)


def check_suite_fit(processor: Processor) -> None:
    """UserError, before any env starts, unless `processor` reads the suite robot's state and writes its actions
    (an official GuidedVLA checkpoint is a LIBERO policy: 8 state dims in, 7 action dims out)."""
    from guidedvla.sim.collect import dataset_features

    features = dataset_features()
    state_dims, action_dims = features["observation.state"]["shape"][0], features["action"]["shape"][0]
    reads = processor.state_norm.size
    writes = processor.action_out_dims or processor.action_norm.size
    if (reads, writes) != (state_dims, action_dims):
        raise UserError(
            f"the checkpoint's processor reads {reads} state dims and writes {writes} action dims, the built-in "
            f"suite's robot has {state_dims} and {action_dims}; it cannot be rolled out here (an official "
            "GuidedVLA checkpoint is a LIBERO policy)"
        )


def load_policy(ckpt: str | Path, tokenizer: str | Path | None = None, device=None, dtype=None):
    """(policy, processor) from a checkpoint: the model through `guidedvla.checkpoint`, the processor from the
    checkpoint's `processor` extra (written at training time with `Processor.to_json()`, or an official
    checkpoint's serving pipeline with the SentencePiece model `tokenizer`, `load_checkpoint`), on `device` in
    `dtype` (`guidedvla.devices.place_model`; default cpu, float32)."""
    from guidedvla.checkpoint import load_checkpoint
    from guidedvla.devices import place_model

    path = resolve(ckpt)
    if not path.exists():
        raise UserError(f"--ckpt {path} does not exist; pass a checkpoint written by `guidedvla train`.")
    model, extras = load_checkpoint(path, tokenizer)
    processor = saved_processor(model.config, extras, f"--ckpt {path}")
    place_model(model.eval(), device or "cpu", dtype)
    return model, processor
