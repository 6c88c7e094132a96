"""The tasks of the `metaworld-any` suite: stock Meta-World MT10 scenes and multi-goal scene families.

A stock Meta-World scene reveals its task (only a drawer-open scene has that drawer), so an image
policy can ignore the instruction. A *family* is one scene with several visibly different targets
(colour + shape) placed at random, where the tasks differ only in which target is asked for; every
episode shows all targets, so a policy that ignores the instruction succeeds about 1 time in 3.
Families extend Meta-World's own environments and scripted experts (see :mod:`any2policy.envs.families`):
the target geoms are added to the stock model and the stock expert is handed the asked target.

Task names follow Meta-World without the ``-v3`` suffix; family tasks are ``<family base>-<colour>``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import yaml

from any2policy.common.errors import ConfigError

SUITE_DIR = Path(__file__).resolve().parents[2] / "datasets" / "metaworld-any"
TASKS_YAML = SUITE_DIR / "tasks.yaml"

# The MT10 set. Each stock task's scene shows everything its expert needs; reach/push/pick-place get a
# larger, opaque goal marker (see VISIBLE_GOAL_TASKS) because Meta-World's 2 cm site is a few pixels.
MT10 = ("reach", "push", "pick-place", "door-open", "drawer-open", "drawer-close", "button-press-topdown",
        "peg-insert-side", "window-open", "window-close")
VISIBLE_GOAL_TASKS = {"reach": 0.03, "push": 0.03, "pick-place": 0.03}  # task -> goal marker radius (m)


@dataclass(frozen=True)
class TargetSpec:
    """One visible target of a family: its colour word, shape word and MuJoCo geom."""

    colour: str  # the word instructions use, e.g. "yellow"
    shape: str  # the word instructions use, e.g. "ball"
    geom: str  # MuJoCo geom type: sphere | box | cylinder
    size: tuple[float, ...]  # MuJoCo geom size (half-extents / radius [, half-height])
    rgba: tuple[float, float, float, float]  # colour
    yaw_deg: float = 0.0  # rotation about the world z axis (a box at 45 deg reads as a diamond)


@dataclass(frozen=True)
class FamilySpec:
    """A multi-goal scene: a Meta-World base task plus targets placed at random in a region."""

    name: str  # family name, e.g. "reach-colors"
    base: str  # the Meta-World task it extends (its scene, success test and scripted expert)
    targets: tuple[TargetSpec, ...]  # all of them are in every episode
    target_low: tuple[float, float, float]  # region the targets' centres are drawn from (m)
    target_high: tuple[float, float, float]
    on_table: bool  # True: flat pads on the table (the goal is the object's height); False: markers in the air
    min_separation: float = 0.12  # between target centres (m, xy): more than twice the family's success radius
    min_object_distance: float = 0.15  # target to the object's start (m, xy): Meta-World's own reset rule
    # The straight xy path to each target (from the hand's start for reach, the object's start otherwise)
    # passes every other target at least this far away (m): more than the success radius, so going
    # straight to the named target never meets another one's success test on the way.
    clear_path: float = 0.07

    def task(self, target: TargetSpec) -> str:
        return f"{self.base}-{target.colour}"


_YELLOW, _BLUE, _GREEN = (0.95, 0.8, 0.05, 1.0), (0.1, 0.3, 0.95, 1.0), (0.1, 0.75, 0.2, 1.0)
# Colours avoid red (the Sawyer arm and Meta-World's puck are red); shapes differ too, so a target is
# identifiable by either cue. Air targets are ~7 cm across (~8 px in the 128 px scene camera): at the
# stock 4-5 cm they were 3-4 px, and a ridge probe on the frozen image tokens trained on 40 layouts
# placed them 5.8 cm off in x vs 3.9 cm now (benchmarks/target_probe.py, docs/sim_suite.md). Visual
# only, so size changes no physics.
_AIR_TARGETS = (
    TargetSpec("yellow", "ball", "sphere", (0.04,), _YELLOW),
    TargetSpec("blue", "cube", "box", (0.035, 0.035, 0.035), _BLUE),
    TargetSpec("green", "cylinder", "cylinder", (0.035, 0.04), _GREEN),
)
# Air targets float at one height: one camera cannot tell a target's height from its depth along the
# view ray, so a goal drawn over z in [0.08, 0.3] was ambiguous from pixels by ~5 cm, the success radius.
_AIR_Z = 0.15
_PAD_TARGETS = (
    TargetSpec("yellow", "disc", "cylinder", (0.045, 0.002), _YELLOW),
    TargetSpec("blue", "square", "box", (0.04, 0.04, 0.002), _BLUE),
    TargetSpec("green", "diamond", "box", (0.035, 0.035, 0.002), _GREEN, yaw_deg=45.0),
)

FAMILIES: dict[str, FamilySpec] = {f.name: f for f in (
    FamilySpec("reach-colors", "reach", _AIR_TARGETS, (-0.2, 0.75, _AIR_Z), (0.2, 0.9, _AIR_Z), on_table=False),
    FamilySpec("push-colors", "push", _PAD_TARGETS, (-0.2, 0.75, 0.0), (0.2, 0.9, 0.0), on_table=True),
    # pick-place succeeds within 7 cm: 12 cm apart, two success balls overlapped (an object in both
    # succeeded for either goal)
    FamilySpec("pick-place-colors", "pick-place", _AIR_TARGETS, (-0.2, 0.75, _AIR_Z), (0.2, 0.9, _AIR_Z),
               on_table=False, min_separation=0.15),
)}


@dataclass(frozen=True)
class TaskSpec:
    """One task of the suite."""

    name: str  # suite task name, e.g. "drawer-open" or "push-blue"
    metaworld: str  # Meta-World environment / expert name, e.g. "drawer-open-v3"
    family: str  # "mt10" for stock scenes, else the family name
    goal: str  # "" for stock scenes, else the target's "<colour> <shape>"
    goal_index: int = -1  # index of the asked target in the family (-1: stock)

    @property
    def family_spec(self) -> FamilySpec | None:
        return FAMILIES.get(self.family)


def _all_tasks() -> dict[str, TaskSpec]:
    tasks = {name: TaskSpec(name, f"{name}-v3", "mt10", "") for name in MT10}
    for fam in FAMILIES.values():
        for i, t in enumerate(fam.targets):
            name = fam.task(t)
            tasks[name] = TaskSpec(name, f"{fam.base}-v3", fam.name, f"{t.colour} {t.shape}", i)
    return tasks


TASKS: dict[str, TaskSpec] = _all_tasks()


def get_task(name: str) -> TaskSpec:
    """Look a task up by suite name (a ``-v3`` suffix is accepted and dropped)."""
    key = name.removesuffix("-v3")
    if key not in TASKS:
        raise ConfigError(f"unknown task {name!r}; the metaworld-any suite has: {', '.join(TASKS)}")
    return TASKS[key]


def family_tasks(family: str) -> list[str]:
    """The task names of a family, in target order."""
    fam = FAMILIES[family]
    return [fam.task(t) for t in fam.targets]


@dataclass(frozen=True)
class TaskTexts:
    """A task's paraphrases and which of them are held out for testing."""

    texts: tuple[str, ...]  # k paraphrases
    held_out: frozenset[int]  # indices only test episodes use

    def for_split(self, split: str) -> list[str]:
        test = split == "test" and self.held_out
        return [t for i, t in enumerate(self.texts) if (i in self.held_out) == bool(test)]


def load_task_texts(path: str | Path = TASKS_YAML) -> tuple[dict[str, TaskTexts], list[str]]:
    """Read the paraphrases and voices of tasks.yaml: ({task: TaskTexts}, voices).

    Only the fields the recorder needs; the full schema is validated by
    ``any2policy.data.instructions.load_tasks_yaml`` at conversion time.
    """
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ConfigError(f"{path}: cannot read tasks file ({e})") from e
    out: dict[str, TaskTexts] = {}
    for name, entry in (doc.get("tasks") or {}).items():
        texts = entry.get("texts") if isinstance(entry, dict) else None
        if not texts or not all(isinstance(t, str) and t.strip() for t in texts):
            raise ConfigError(f"{path}: tasks.{name}.texts must be a non-empty list of strings")
        held = (entry.get("held_out") or {}).get("texts") or []
        if any(not isinstance(i, int) or not 0 <= i < len(texts) for i in held) or len(held) >= len(texts):
            raise ConfigError(f"{path}: tasks.{name}.held_out.texts must index texts and keep one for training")
        out[name] = TaskTexts(tuple(texts), frozenset(held))
    voices = list(doc.get("voices") or ["en-us"])
    return out, voices
