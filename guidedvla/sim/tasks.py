"""The built-in task suite: which Meta-World tasks, what each factor means in them, and how they are named.

Every task carries three small tables, written by hand from the scripted expert's source:
- `skills`: the expert's branch (ordinal of the `return` in `_desired_pos`, or of the `to_pos =` line in
  `get_action`, optionally "/" the ordinal of the `return` in `_grab_effort`) -> a name in `SKILLS`;
- `roles`: the bodies whose pixels form the object mask, for the object being acted on (reach, grasp, press,
  pull) and for the destination (lift, transport, place, insert, push); paper appendix, stage-aware masks;
- `instructions`: paraphrases; the first `N_TRAIN_PARAPHRASES` are used for collection, the rest are held out
  for the `language` perturbation.
"""

from __future__ import annotations

import dataclasses

from guidedvla.errors import UserError

# One shared skill vocabulary; id 0 is the null / transition class (paper: K task-level skills + 1 null).
SKILLS: tuple[str, ...] = (
    "null",
    "reach",
    "grasp",
    "lift",
    "transport",
    "place",
    "push",
    "press",
    "pull",
    "insert",
)
SKILL_IDS = {name: i for i, name in enumerate(SKILLS)}

# Which role's mask a skill looks at (paper appendix: the object to grasp while reaching and grasping, the
# destination while transporting and placing). Skills absent here (null) have no mask: unlabelled.
SKILL_ROLE = {
    "reach": "object",
    "grasp": "object",
    "press": "object",
    "pull": "object",
    "lift": "destination",
    "transport": "destination",
    "place": "destination",
    "push": "destination",
    "insert": "destination",
}

N_TRAIN_PARAPHRASES = 3

# Colours of the look-alike pucks in grounding tasks: the target gets one, the look-alikes the others.
PUCK_COLOURS = {"red": (0.85, 0.1, 0.1), "blue": (0.1, 0.25, 0.9), "green": (0.1, 0.7, 0.15)}


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """One suite task. `env` is the Meta-World v3 name; `factors` says which factor the task is chosen for."""

    name: str
    env: str
    factors: tuple[str, ...]
    skills: dict[str, str]
    phase_order: tuple[str, ...]
    roles: dict[str, tuple[str, ...]]
    instructions: tuple[str, ...]
    max_steps: int = 200
    # Look-alike copies of the target puck (grounding): the instruction names the target's colour.
    lookalikes: int = 0
    # A destination that is only a site gets a visible marker of this shape: "disc" on the table, "sphere" in air.
    goal_marker: str | None = None

    def __post_init__(self):
        unknown = {s for s in self.skills.values() if s not in SKILL_IDS} | {
            s for s in self.phase_order if s not in SKILL_IDS
        }
        if unknown:
            raise ValueError(f"{self.name}: skills {sorted(unknown)} are not in SKILLS")
        if set(self.skills.values()) - set(self.phase_order):
            raise ValueError(f"{self.name}: every named skill must appear in phase_order")
        if len(self.instructions) <= N_TRAIN_PARAPHRASES:
            raise ValueError(
                f"{self.name}: needs held-out paraphrases beyond the first {N_TRAIN_PARAPHRASES}"
            )
        if self.lookalikes and not all("{colour}" in t for t in self.instructions):
            raise ValueError(f"{self.name}: grounding instructions must name the target's {{colour}}")


TASKS: dict[str, TaskSpec] = {
    t.name: t
    for t in [
        TaskSpec(
            name="pick-place",
            env="pick-place-v3",
            factors=("object", "skill"),
            # above puck | descend (open / closing) | wait for the grip | to goal
            skills={"0": "reach", "1/1": "reach", "1/0": "grasp", "2": "grasp", "3": "transport"},
            phase_order=("reach", "grasp", "transport"),
            roles={"object": ("obj",), "destination": ("goal_marker",)},
            instructions=(
                "pick up the {colour} puck and place it at the goal",
                "put the {colour} puck on the yellow target",
                "grab the {colour} puck and move it to the goal",
                "move the {colour} disc to the marked spot",
                "take the {colour} puck over to the target",
            ),
            lookalikes=2,
            goal_marker="sphere",
        ),
        TaskSpec(
            name="push",
            env="push-v3",
            factors=("object",),
            # above puck | descend (open / closing) | to goal
            skills={"0": "reach", "1/0": "reach", "1/1": "grasp", "2": "push"},
            phase_order=("reach", "grasp", "push"),
            roles={"object": ("obj",), "destination": ("goal_marker",)},
            instructions=(
                "push the {colour} puck to the goal",
                "slide the {colour} puck onto the target",
                "move the {colour} puck across the table to the goal",
                "shove the {colour} disc to the marked spot",
                "nudge the {colour} puck over to the target",
            ),
            lookalikes=2,
            goal_marker="disc",
        ),
        TaskSpec(
            name="assembly",
            env="assembly-v3",
            factors=("skill", "depth"),
            # above wrench | lower onto peg | descend (open / gripping) | rise to peg height | over peg
            skills={
                "0": "reach",
                "1": "place",
                "2/0": "reach",
                "2/1": "grasp",
                "3": "lift",
                "4": "transport",
            },
            phase_order=("reach", "grasp", "lift", "transport", "place"),
            roles={"object": ("RoundNut",), "destination": ("peg",)},
            instructions=(
                "put the nut onto the peg",
                "pick up the ring and slide it over the peg",
                "assemble the nut on the peg",
                "fit the round nut onto the post",
                "place the ring around the peg",
            ),
        ),
        TaskSpec(
            name="stick-push",
            env="stick-push-v3",
            factors=("skill", "object"),
            # above stick | descend | align with thermos | level with thermos | push thermos | to goal
            skills={
                "0": "reach",
                "1/0": "reach",
                "1/1": "grasp",
                "2": "transport",
                "3": "transport",
                "4": "push",
                "5": "push",
            },
            phase_order=("reach", "grasp", "transport", "push"),
            roles={"object": ("stick",), "destination": ("object",)},
            instructions=(
                "use the stick to push the thermos to the goal",
                "grab the stick and shove the bottle forward with it",
                "pick up the stick and push the thermos with it",
                "push the flask using the stick",
                "with the stick, move the thermos to the target",
            ),
        ),
        TaskSpec(
            name="peg-insert-side",
            env="peg-insert-side-v3",
            factors=("skill", "depth"),
            # above peg | descend | to the pre-insert point | insert
            skills={"0": "reach", "1/0": "reach", "1/1": "grasp", "2": "transport", "3": "insert"},
            phase_order=("reach", "grasp", "transport", "insert"),
            roles={"object": ("peg",), "destination": ("box",)},
            instructions=(
                "insert the peg into the hole in the box",
                "pick up the peg and push it sideways into the hole",
                "put the peg in the side hole",
                "slot the peg into the box's opening",
                "slide the peg into the hole from the side",
            ),
            max_steps=300,
        ),
        TaskSpec(
            name="button-press-topdown",
            env="button-press-topdown-v3",
            factors=("depth",),
            # align above | press
            skills={"0": "reach", "1": "press"},
            phase_order=("reach", "press"),
            roles={"object": ("button",), "destination": ("button",)},
            instructions=(
                "press the button from the top",
                "push the button down",
                "ring the bell by pressing it",
                "tap the button from above",
                "press down on the red button",
            ),
        ),
        TaskSpec(
            name="drawer-open",
            env="drawer-open-v3",
            factors=("depth", "skill"),
            # above handle | drop to handle | pull
            skills={"0": "reach", "1": "reach", "2": "pull"},
            phase_order=("reach", "pull"),
            roles={"object": ("drawer_link",), "destination": ("drawer_link",)},
            instructions=(
                "open the drawer",
                "pull the drawer open",
                "grab the drawer handle and pull it out",
                "slide the drawer out toward you",
                "draw the drawer out by its handle",
            ),
        ),
        TaskSpec(
            name="basketball",
            env="basketball-v3",
            factors=("skill", "object"),
            # above ball | descend (open / gripping) | lift to hoop height | to hoop
            skills={"0": "reach", "1/0": "reach", "1/1": "grasp", "2": "lift", "3": "transport"},
            phase_order=("reach", "grasp", "lift", "transport"),
            roles={"object": ("bsktball",), "destination": ("basket_goal",)},
            instructions=(
                "put the ball in the hoop",
                "pick up the basketball and dunk it",
                "grab the ball and drop it into the basket",
                "score a basket with the ball",
                "lift the ball into the hoop",
            ),
        ),
    ]
}

SUITES: dict[str, tuple[str, ...]] = {
    "mt8": tuple(TASKS),
    "grounding": ("pick-place", "push"),
    "multistage": ("assembly", "stick-push", "peg-insert-side", "basketball"),
    "geometry": ("button-press-topdown", "peg-insert-side", "drawer-open"),
}


def resolve_tasks(suite: str | None = None, tasks: str | list[str] | None = None) -> list[TaskSpec]:
    """Tasks named by a suite (`mt8`, ...) or by a comma-separated list (`-v3` suffixes accepted), not both: a
    suite with a task list has no single obvious meaning (union or intersection), so the pair is refused."""
    if suite and tasks:
        raise UserError(
            f"--suite {suite} and --tasks {tasks if isinstance(tasks, str) else ','.join(tasks)} both choose "
            "tasks; pass --suite alone for all of its tasks or --tasks alone for just those"
        )
    names: list[str] = []
    if suite:
        if suite not in SUITES:
            raise UserError(f"--suite {suite!r} is unknown; choose one of {', '.join(SUITES)}")
        names += SUITES[suite]
    if tasks:
        items = tasks.split(",") if isinstance(tasks, str) else list(tasks)
        for item in (i.strip() for i in items):
            name = item.removesuffix("-v3")
            if name not in TASKS:
                raise UserError(f"--tasks {item!r} is not a suite task; choose from {', '.join(TASKS)}")
            if name not in names:
                names.append(name)
    if not names:
        raise UserError("no tasks given: pass --suite (e.g. mt8) or --tasks NAME[,NAME...]")
    return [TASKS[n] for n in names]
