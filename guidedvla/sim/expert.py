"""The scripted expert, its phases, and one recorded episode.

Meta-World's policies are stateless `if/elif` chains (notes/simulation.md 2.4), so which branch fired is a
deterministic per-step phase. `BranchTracer` records it generically with `sys.settrace`, limited to the policy's
own functions: the ordinal (in source order) of the `return` that ran in `_desired_pos`, or of the `to_pos =`
line that ran in `get_action`, and of the `return` that ran in `_grab_effort`. A task's `skills` table maps
"p" or "p/g" onto the shared vocabulary; `smooth_phases` removes flicker.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import sys
import textwrap
import warnings

import numpy as np

from guidedvla.sim.env import Frame, SuiteEnv
from guidedvla.sim.tasks import SKILL_IDS, SKILL_ROLE, SKILLS, TaskSpec

MIN_SEGMENT = 4  # steps; shorter phase segments are merged into their neighbour


def _branch_lines(func, kind: type[ast.AST], target: str | None = None) -> dict[int, int]:
    """Absolute line number -> ordinal of each `return` (or `target = ...` assignment) in `func`'s source."""
    func = inspect.unwrap(func)
    lines, first = inspect.getsourcelines(func)
    tree = ast.parse(textwrap.dedent("".join(lines)))
    nodes = [
        n
        for n in ast.walk(tree)
        if isinstance(n, kind)
        and (target is None or any(isinstance(t, ast.Name) and t.id == target for t in n.targets))
    ]
    return {first + n.lineno - 1: i for i, n in enumerate(sorted(nodes, key=lambda n: n.lineno))}


class BranchTracer:
    """Which branch of a Meta-World policy produced the last action, as the key "p" or "p/g"."""

    def __init__(self, policy):
        cls = type(policy)
        self.policy = policy
        self._watch: dict[object, tuple[str, dict[int, int]]] = {}
        if hasattr(cls, "_desired_pos"):
            self._watch[inspect.unwrap(cls._desired_pos).__code__] = (
                "p",
                _branch_lines(cls._desired_pos, ast.Return),
            )
        else:
            lines = _branch_lines(cls.get_action, ast.Assign, "to_pos")
            self._watch[inspect.unwrap(cls.get_action).__code__] = ("p", lines)
        if hasattr(cls, "_grab_effort"):
            self._watch[inspect.unwrap(cls._grab_effort).__code__] = (
                "g",
                _branch_lines(cls._grab_effort, ast.Return),
            )
        self._hit: dict[str, int] = {}

    def _trace(self, frame, event, arg):
        if event != "call":
            return None
        watched = self._watch.get(frame.f_code)
        if watched is None:
            return None
        slot, lines = watched

        def local(frame, event, arg):
            if event == "line" and frame.f_lineno in lines:
                self._hit[slot] = lines[frame.f_lineno]
            return local

        return local

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, str]:
        self._hit = {}
        previous = sys.gettrace()
        sys.settrace(self._trace)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # "Constant(s) may be too high": the env clips actions anyway
                action = self.policy.get_action(obs)
        finally:
            sys.settrace(previous)
        key = str(self._hit.get("p", "?"))
        if "g" in self._hit:
            key += f"/{self._hit['g']}"
        return np.asarray(action, dtype=np.float32), key


def make_expert(task: TaskSpec):
    from metaworld.policies import ENV_POLICY_MAP

    return ENV_POLICY_MAP[task.env]()


def branch_skill(task: TaskSpec, key: str) -> str:
    """The task's name for a branch key: the "p/g" entry, else the "p" entry, else null."""
    return task.skills.get(key) or task.skills.get(key.split("/")[0]) or "null"


def smooth_phases(skill_ids: np.ndarray, min_len: int = MIN_SEGMENT) -> np.ndarray:
    """Merge every run shorter than `min_len` into the run before it (the first run into the one after), so a
    branch that fires for a step or two does not flicker the label."""
    ids = np.asarray(skill_ids, dtype=np.int64).copy()
    while True:
        starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
        ends = np.r_[starts[1:], len(ids)]
        lengths = ends - starts
        if len(starts) <= 1 or lengths.min() >= min_len:
            return ids
        k = int(np.argmin(lengths))
        ids[starts[k] : ends[k]] = ids[starts[k] - 1] if k > 0 else ids[ends[k]]


def monotone_phases(skill_ids: np.ndarray, order: tuple[str, ...]) -> np.ndarray:
    """Relabel a return to an earlier phase as the phase already reached: the experts re-enter an earlier branch
    when the held object slips a little (peg-insert-side, basketball), which is a retry within the stage, not
    a new stage. Null steps stay null."""
    ids = np.asarray(skill_ids, dtype=np.int64).copy()
    rank = {SKILL_IDS[name]: r for r, name in enumerate(order)}
    reached = -1
    for t, sid in enumerate(ids):
        if sid not in rank:
            continue
        reached = max(reached, rank[sid])
        ids[t] = SKILL_IDS[order[reached]]
    return ids


def phase_segments(skill_ids: np.ndarray) -> list[tuple[str, int, int]]:
    """(skill name, first step, end step) per run."""
    ids = np.asarray(skill_ids)
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    ends = np.r_[starts[1:], len(ids)]
    return [(SKILLS[int(ids[s])], int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


@dataclasses.dataclass
class Episode:
    """One expert episode, frame-major arrays ready for the dataset writer."""

    task: str
    seed: int
    perturbation: str
    instruction: str
    success: bool
    frames: dict[str, np.ndarray]
    phases: list[tuple[str, int, int]]

    @property
    def length(self) -> int:
        return len(self.frames["action"])

    def meta(self) -> dict:
        return {
            "task_name": self.task,
            "seed": self.seed,
            "perturbation": self.perturbation,
            "instruction": self.instruction,
            "success": self.success,
            "phases": [{"skill": name, "start": start, "end": end} for name, start, end in self.phases],
        }


def stage_masks(frames: list[Frame], skill_ids: np.ndarray, camera: str) -> np.ndarray:
    """uint8 [T, H, W]: the mask of the role each step's skill looks at (empty for null: unlabelled)."""
    out = np.zeros((len(frames), *frames[0].rgb[camera].shape[:2]), dtype=np.uint8)
    for t, (frame, sid) in enumerate(zip(frames, skill_ids, strict=True)):
        role = SKILL_ROLE.get(SKILLS[int(sid)])
        if role is not None:
            out[t] = frame.masks[camera][role]
    return out


def run_expert(env: SuiteEnv, seed: int, *, max_steps: int | None = None) -> Episode:
    """Reset to `seed`, run the scripted expert until success or the task's horizon, and label every step.
    An env built with render=False records only state, action and skill ids."""
    task = env.task
    horizon = max_steps or task.max_steps
    render = env.renderer is not None
    tracer = BranchTracer(make_expert(task))
    frame = env.reset(seed)
    frames, states, actions, keys, solved = [], [], [], [], []
    success = False
    for _ in range(horizon):
        action, key = tracer.act(env.expert_obs())
        frames.append(frame)
        states.append(env.state)
        actions.append(action)
        keys.append(key)
        frame, success = env.step(action, observe=render)
        solved.append(success)
        if success:
            break
    raw = np.array([SKILL_IDS[branch_skill(task, k)] for k in keys], dtype=np.int64)
    skill_ids = smooth_phases(monotone_phases(smooth_phases(raw), task.phase_order))
    data = {
        "observation.state": np.stack(states).astype(np.float32),
        "action": np.clip(np.stack(actions), -1, 1).astype(np.float32),
        "observation.skill_id": skill_ids,
        "next.success": np.array(solved, dtype=bool),  # the task is solved after this step's action
    }
    if render:
        for cam in frames[0].rgb:
            data[f"observation.images.{cam}"] = np.stack([f.rgb[cam] for f in frames])
            data[f"observation.object_mask.{cam}"] = stage_masks(frames, skill_ids, cam)
        data["observation.depth"] = np.stack([f.depth for f in frames]).astype(np.float32)
    return Episode(
        task=task.name,
        seed=int(seed),
        perturbation=env.perturbation.name,
        instruction=env.instruction,
        success=success,
        frames=data,
        phases=phase_segments(skill_ids),
    )
