"""The stage columns of the paper's stage-wise table (``tab:steps``), per task.

Each task reports its raw stage fields at the end of an episode (see the task modules in
:mod:`recat_rl.envs`); a :class:`StageColumn` turns them into one countable outcome, so that a
table row reads "x % of the rollouts reached this stage". Columns per task (paper names in
brackets; N is the instructed count, T the instructed wait):

- ``count`` (*Plant*): ``scoops_none`` no scoop ["0 scoops"], ``scoops_under`` 1 .. N-1
  scoops ["1 scoop"], ``scoops_exact`` N scoops ["2 scoops"], ``scoops_over`` more than N
  ["3 or more"] (mutually exclusive, by the scoops made before the episode ended; together
  every rollout), ``tool_down`` (the scoop was put on the pad), ``flower_planted`` (only when
  some episode's instruction has the flower stage, field ``plant_flower``, True if absent) and
  ``success`` (exactly N scoops, tool down, flower planted if instructed; the paper merges the
  last two because its flower is only planted after the scoops).
- ``timer`` (*Pot timer*): ``pot_on_stove``, ``wait_early`` ["No wait": left the wait before
  the window], ``wait_late`` ["Wrong wait": left after the window, or still waiting past it],
  ``wait_ok`` ["~30 s wait"], ``pepper_in_pot``, ``success``.
- ``recall`` (*Sponge*): ``on_plate`` ["Pick sponge, put on plate"], ``returned_wrong``
  ["Returned to wrong position"], ``success`` ["Returned to same position / Success"].
- ``pick_place``: ``grasped``, ``success`` (placed on the target).

Any other task gets one column per boolean stage field, then ``success``.

Examples:
    >>> episodes = [{"scoops": 2, "tool_down": True, "flower_planted": True, "count_target": 2}]
    >>> [c.label for c in stage_columns("count", episodes)][:4]
    ['0 scoops', '1 scoop', '2 scoops', '3 or more']
    >>> [c.counts(episodes[0], True) for c in stage_columns("count", episodes)]
    [False, False, True, False, True, True, True]
    >>> short = [{**episodes[0], "flower_planted": False, "plant_flower": False}]
    >>> [c.key for c in stage_columns("count", short)][-2:]
    ['tool_down', 'success']
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

Stages = dict[str, Any]


@dataclass(frozen=True)
class StageColumn:
    """One column of the stage-wise table: ``test(stages, success)`` says if an episode counts."""

    key: str
    label: str
    test: Callable[[Stages, bool], bool]

    def counts(self, stages: Stages, success: bool) -> bool:
        """Whether an episode with these final ``stages`` and ``success`` counts in the column."""
        try:
            return bool(self.test(stages, success))
        except KeyError as err:
            raise ValueError(
                f"stages: column {self.key!r} needs the stage field {err.args[0]!r}; "
                f"got fields {sorted(stages)}"
            ) from None


def _field(name: str) -> Callable[[Stages, bool], bool]:
    return lambda s, _: bool(s[name])


def _success(s: Stages, success: bool) -> bool:
    return bool(success)


def _uniform(episodes: Sequence[Stages], name: str) -> Any | None:
    values = {e.get(name) for e in episodes}
    return values.pop() if len(values) == 1 else None


def _count_columns(episodes: Sequence[Stages]) -> list[StageColumn]:
    n = _uniform(episodes, "count_target")
    if n is None:
        under, exact, over = "fewer than N scoops", "N scoops", "more than N scoops"
    else:
        n = int(n)
        under = "1 scoop" if n == 2 else f"1-{n - 1} scoops"
        exact = f"{n} scoop" + ("s" if n > 1 else "")
        over = f"{n + 1} or more"
    columns = [
        StageColumn("scoops_none", "0 scoops", lambda s, _: s["scoops"] == 0),
        StageColumn("scoops_under", under, lambda s, _: 1 <= s["scoops"] < s["count_target"]),
        StageColumn("scoops_exact", exact, lambda s, _: s["scoops"] == s["count_target"]),
        StageColumn("scoops_over", over, lambda s, _: s["scoops"] > s["count_target"]),
        StageColumn("tool_down", "scoop put down", _field("tool_down")),
        StageColumn("flower_planted", "flower planted", _field("flower_planted")),
        StageColumn("success", "success", _success),
    ]
    if n == 1:  # 1 .. N-1 scoops is no column
        columns = [c for c in columns if c.key != "scoops_under"]
    if not any(e.get("plant_flower", True) for e in episodes):
        columns = [c for c in columns if c.key != "flower_planted"]
    return columns


def _timer_columns(episodes: Sequence[Stages]) -> list[StageColumn]:
    t = _uniform(episodes, "wait_target")
    wait = "correct wait" if t is None else f"≈{float(t):g} s wait"
    return [
        StageColumn("pot_on_stove", "pot on stove", _field("pot_on_stove")),
        StageColumn("wait_early", "no wait (left early)", _field("wait_early")),
        StageColumn("wait_late", "wrong wait (late)", _field("wait_late")),
        StageColumn("wait_ok", wait, _field("wait_ok")),
        StageColumn("pepper_in_pot", "pepper in the pot", _field("pepper_in_pot")),
        StageColumn("success", "success", _success),
    ]


def _recall_columns(episodes: Sequence[Stages]) -> list[StageColumn]:
    return [
        StageColumn("on_plate", "sponge on plate", _field("on_plate")),
        StageColumn("returned_wrong", "returned to wrong position", _field("returned_wrong")),
        StageColumn("success", "returned to same position (success)", _success),
    ]


def _pick_place_columns(episodes: Sequence[Stages]) -> list[StageColumn]:
    return [
        StageColumn("grasped", "cube grasped", _field("grasped")),
        StageColumn("success", "placed (success)", _success),
    ]


_TASK_COLUMNS: dict[str, Callable[[Sequence[Stages]], list[StageColumn]]] = {
    "count": _count_columns,
    "timer": _timer_columns,
    "recall": _recall_columns,
    "pick_place": _pick_place_columns,
}

TASK_LABELS: dict[str, str] = {
    "count": "count (plant)",
    "timer": "timer (pot timer)",
    "recall": "recall (sponge)",
    "pick_place": "pick_place",
}
"""Display names of the tasks in tables and plots (the paper's task in brackets)."""


def stage_columns(task: str, episodes: Sequence[Stages]) -> list[StageColumn]:
    """The stage columns of ``task``; ``episodes`` (final stage dicts) fix the labels' N / T."""
    if task in _TASK_COLUMNS:
        return _TASK_COLUMNS[task](episodes)
    names = [k for k, v in (episodes[0] if episodes else {}).items() if isinstance(v, bool)]
    return [StageColumn(k, k.replace("_", " "), _field(k)) for k in names] + [
        StageColumn("success", "success", _success)
    ]


def check_methods(aggregated_by_method: Mapping[str, Mapping[str, Any]]) -> None:
    """Raise ``ValueError`` unless the argument maps method names to ``aggregate`` blocks."""
    if not aggregated_by_method or not all(
        isinstance(a, Mapping) and "tasks" in a for a in aggregated_by_method.values()
    ):
        raise ValueError(
            "aggregated_by_method: expected a non-empty {method: aggregate(...)} mapping"
        )


def task_columns(
    aggregated_by_method: Mapping[str, Mapping[str, Any]],
) -> dict[str, list[tuple[str, str]]]:
    """``{task: [(column key, label), ...]}`` over all methods, in order of first appearance."""
    check_methods(aggregated_by_method)
    columns: dict[str, list[tuple[str, str]]] = {}
    for agg in aggregated_by_method.values():
        for task, block in agg["tasks"].items():
            known = columns.setdefault(task, [])
            for key, stage in block["stages"].items():
                if key not in {k for k, _ in known}:
                    known.append((key, stage["label"]))
    return columns
