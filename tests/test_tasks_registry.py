"""The task registry: every task owns its story, and a new task is one class plus one entry."""

from __future__ import annotations

import ast
import importlib
import inspect
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import pytest

import recat_rl.envs as envs_package
from recat_rl.envs import TASKS, make_env, make_expert, registry
from recat_rl.envs.base import PandaTaskEnv
from recat_rl.envs.experts import HOVER, Planner
from recat_rl.envs.pick_place import CUBE_HALF
from recat_rl.envs.probes import expert_trajectory
from recat_rl.evaluation import ExpertPolicy, aggregate, run_episodes, stage_columns
from recat_rl.evaluation.stages import TASK_LABELS


class LiftEnv(PandaTaskEnv):
    """A task written as a newcomer would: lift the cube above ``LIFT_Z``."""

    LIFT_Z = 0.15
    task: ClassVar[str] = "lift"
    stage_fields: ClassVar[dict[str, type]] = {"grasped": bool, "height": float, "lifted": bool}

    def make_instruction(self) -> str:
        return "lift the cube"

    def parse_instruction(self, instruction: str) -> None:
        if "cube" not in instruction:
            raise ValueError(f"instruction {instruction!r}: expected one about the cube")

    def step_limit(self) -> int:
        return 120

    def build_scene(self, options: dict[str, Any]) -> None:
        self.cube_xy = self.sample_layout({"cube_xy": 0.0}, {})["cube_xy"]
        self.cube = self.box((CUBE_HALF,) * 3, (*self.cube_xy, CUBE_HALF), (0.2, 0.3, 0.9, 1))
        self.arm.make_graspable(self.cube, grasp_width=0.05)
        self.grasped = self.lifted = False

    def update_stage(self) -> bool:
        self.grasped |= self.arm.held == self.cube
        self.lifted = bool(self.grasped and self.position(self.cube)[2] > self.LIFT_Z)
        return self.lifted

    def stage(self) -> dict[str, Any]:
        height = float(self.position(self.cube)[2])
        return {"grasped": self.grasped, "height": height, "lifted": self.lifted}

    @property
    def success(self) -> bool:
        return self.lifted

    def expert_plan(self, plan: Planner) -> None:
        plan.pick(self.cube_xy, CUBE_HALF, lift=HOVER)


@pytest.fixture
def lift_registered(monkeypatch):
    """The one registry entry of the new task (and its gymnasium id, removed afterwards)."""
    entry = registry.TaskEntry("recat_rl/Lift-v0", f"{__name__}:LiftEnv", "lift (test)")
    monkeypatch.setitem(TASKS, "lift", entry)
    monkeypatch.setitem(TASK_LABELS, "lift", entry.label)
    registry.register()
    yield entry
    gym.registry.pop(entry.gym_id)


def test_a_task_added_with_one_class_and_one_entry_runs_end_to_end(lift_registered):
    """make_env, the expert, evaluation and the stage table need nothing but the two."""
    assert registry.gym_id("lift") == "recat_rl/Lift-v0"
    assert registry.task_class("recat_rl/Lift-v0") is LiftEnv
    env = make_env("lift", image_size=16, render_images=False)
    assert env.rollout(2)["next", "lifted"].shape == (2, 1)
    env.close()
    results = run_episodes(
        ExpertPolicy(), "lift", episodes=2, num_envs=1, env_options={"render_images": False}
    )
    assert all(r.success for r in results)
    block = aggregate(results)["tasks"]["lift"]
    # the default columns: the boolean stage fields in order, then success
    assert list(block["stages"]) == ["grasped", "lifted", "success"]
    assert [s["rate"] for s in block["stages"].values()] == [1.0, 1.0, 1.0]


@pytest.mark.parametrize("name", sorted(TASKS))
def test_every_registered_task_holds_its_story(name):
    cls = TASKS[name].load()
    assert cls is registry.task_class(name) is registry.task_class(TASKS[name].gym_id)
    assert issubclass(cls, PandaTaskEnv) and cls.task == name
    assert not inspect.isabstract(cls)  # its expert plan included
    assert gym.spec(TASKS[name].gym_id).entry_point == TASKS[name].entry_point
    env = cls(render_images=False)
    traj = expert_trajectory(env, seed=1)
    env.close()
    final = {k: traj.infos[-1][k] for k in cls.stage_fields}
    assert set(traj.infos[-1]) == {*cls.stage_fields, "success"}
    assert traj.infos[-1]["success"]
    columns = cls.stage_columns([final])
    assert columns[-1].key == "success"
    assert [c.key for c in stage_columns(name, [final])] == [c.key for c in columns]
    counted = [c.key for c in columns if c.counts(final, True)]
    assert "success" in counted and len(counted) >= 2  # the expert reached a stage before it


def test_unknown_tasks_get_the_boolean_fields_and_no_class():
    assert registry.task_class("sorting") is None
    columns = stage_columns("sorting", [{"sorted": True, "moves": 3, "dropped": False}])
    assert [c.key for c in columns] == ["sorted", "dropped", "success"]


def test_make_expert_refuses_an_env_that_is_no_panda_task():
    from recat_rl.envs.cue_recall import CueRecallEnv

    with pytest.raises(ValueError, match="expected a Panda task env"):
        make_expert(CueRecallEnv())


def _imports(tree: ast.AST) -> set[str]:
    """The ``recat_rl.envs`` modules a module imports, anywhere but under ``TYPE_CHECKING``."""
    skipped = {
        id(n)
        for node in ast.walk(tree)
        if isinstance(node, ast.If) and ast.unparse(node.test).endswith("TYPE_CHECKING")
        for n in ast.walk(node)
    }
    names = set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.ImportFrom):
            names.add(node.module or "")
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return {n for n in names if n.startswith("recat_rl.envs.")}


def test_the_envs_package_has_no_import_cycle():
    """No module of recat_rl.envs imports (at import or call time) one that imports it back."""
    root = Path(envs_package.__file__).parent
    graph = {}
    for path in root.rglob("*.py"):
        parts = path.relative_to(root.parent).with_suffix("").parts
        module = ".".join(("recat_rl", *parts)).removesuffix(".__init__")
        graph[module] = _imports(ast.parse(path.read_text()))

    def reaches(start: str, target: str, seen: frozenset) -> bool:
        return any(
            nxt == target or (nxt not in seen and reaches(nxt, target, seen | {nxt}))
            for nxt in graph.get(start, ())
        )

    assert len(graph) > 15 and graph["recat_rl.envs.count"]  # the graph is read
    assert [m for m in graph if reaches(m, m, frozenset())] == []
    assert importlib.util.find_spec("recat_rl.envs.plans") is None  # the old plan registry
