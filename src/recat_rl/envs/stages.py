"""What a task tells evaluation about its episodes: stage fields and stage-table columns.

A task reports raw *stage fields* in ``info`` after every step (:attr:`StagedTask.stage_fields`,
name -> type: ``scoops: int``, ``tool_down: bool`` ...). Its *stage columns*
(:meth:`StagedTask.stage_columns`) turn the final fields of an episode into the countable
outcomes of the paper's stage-wise table (``tab:steps``), so that a row reads "x % of the
rollouts reached this stage". The default is one column per boolean stage field, in field
order, then ``success``; a task overrides it with its own table (see each task's
``stage_columns``). This module needs no simulator, so evaluation reads the columns from the
task class (:func:`recat_rl.evaluation.stages.stage_columns`).

Examples:
    >>> class Door(StagedTask):
    ...     stage_fields = {"opened": bool, "pushes": int, "closed": bool}
    >>> [(c.key, c.label) for c in Door.stage_columns([])]
    [('opened', 'opened'), ('closed', 'closed'), ('success', 'success')]
    >>> [c.counts({"opened": True, "pushes": 3, "closed": False}, False)
    ...  for c in Door.stage_columns([])]
    [True, False, False]
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

Stages = Mapping[str, Any]


@dataclass(frozen=True)
class StageColumn:
    """One column of the stage-wise table: ``test(stages, success)`` says if an episode counts.

    Examples:
        >>> column = StageColumn("many", "3 or more", lambda s, _: s["scoops"] >= 3)
        >>> column.counts({"scoops": 4}, False)
        True
        >>> column.counts({"tool_down": True}, False)
        Traceback (most recent call last):
        ...
        ValueError: stages: column 'many' needs the stage field 'scoops'; got fields ['tool_down']
    """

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


def field_column(name: str, label: str) -> StageColumn:
    """The column counting the episodes whose boolean stage field ``name`` is true.

    Examples:
        >>> field_column("grasped", "cube grasped").counts({"grasped": True}, False)
        True
    """
    return StageColumn(name, label, lambda s, _: bool(s[name]))


def success_column(label: str = "success") -> StageColumn:
    """The column counting the successful episodes (every table's last).

    Examples:
        >>> success_column().counts({}, True), success_column().key
        (True, 'success')
    """
    return StageColumn("success", label, lambda _, success: bool(success))


def boolean_columns(names: Iterable[str]) -> list[StageColumn]:
    """One :func:`field_column` per name (labelled with its words), then :func:`success_column`.

    Examples:
        >>> [c.label for c in boolean_columns(["on_plate", "returned"])]
        ['on plate', 'returned', 'success']
    """
    return [field_column(n, n.replace("_", " ")) for n in names] + [success_column()]


def uniform(episodes: Sequence[Stages], name: str) -> Any | None:
    """The value of stage field ``name`` when every episode has the same one, else ``None``
    (column labels then name it, e.g. ``"2 scoops"``, or stay generic, ``"N scoops"``).

    Examples:
        >>> uniform([{"count_target": 2}, {"count_target": 2}], "count_target")
        2
        >>> uniform([{"count_target": 2}, {"count_target": 3}], "count_target") is None
        True
    """
    values = {e.get(name) for e in episodes}
    return values.pop() if len(values) == 1 else None


class StagedTask:
    """The stage contract of a task class (Panda and ManiSkill): its :attr:`stage_fields` and
    :meth:`stage_columns`."""

    stage_fields: ClassVar[dict[str, type]] = {}
    """the fields the task reports in ``info`` (name -> ``bool`` / ``int`` / ``float``)"""

    @classmethod
    def stage_columns(cls, episodes: Sequence[Stages]) -> list[StageColumn]:
        """The columns of the task's stage-wise table; ``episodes`` (final stage dicts) may fix
        the labels (e.g. the instructed count). Default: :func:`boolean_columns` of the boolean
        :attr:`stage_fields`."""
        return boolean_columns(k for k, kind in cls.stage_fields.items() if kind is bool)

    @classmethod
    def progress_caption(cls, stages: Stages) -> str:
        """The task's progress so far, in words, for video captions (``""``: none to show).
        Default: every numeric stage field, ``"name: value"``.

        Examples:
            >>> StagedTask.progress_caption({"scoops": 1, "tool_down": False})
            'scoops: 1'
        """
        return ", ".join(
            f"{k.replace('_', ' ')}: {v:g}"
            for k, v in stages.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool)
        )
