"""Reading the task parameter (a count or a duration) out of a language instruction.

An instruction that names the object as :data:`HELD` (``"the sponge in the gripper"``, ``"the
pot in the gripper"``) starts the episode with the gripper closed on it where it rests
(:func:`starts_held`; the tasks that support it say so).

A number is written as a digit string or an English word ("two", "3"). The tasks state which
values they support; anything else is a ``ValueError`` that names the instruction and the
supported values, so a typo never silently falls back to a default.

Examples:
    >>> parse_number("transfer three scoops of soil", "scoop", range(1, 6))
    3
    >>> parse_number("wait 2 seconds", "second", range(2, 5))
    2
    >>> parse_number("wait nine seconds", "second", range(2, 5))
    Traceback (most recent call last):
    ...
    ValueError: instruction 'wait nine seconds': 9 second(s) is not supported; expected one of [2, 3, 4]
"""

from __future__ import annotations

import re
from collections.abc import Sequence

WORDS = {
    "zero": 0,
    "one": 1,
    "a": 1,
    "an": 1,
    "two": 2,
    "three": 3,
    "four": 4,
    "five": 5,
    "six": 6,
    "seven": 7,
    "eight": 8,
    "nine": 9,
    "ten": 10,
}
NAMES = {v: k for k, v in WORDS.items() if k not in ("a", "an")}
HELD = "in the gripper"
"""the words of an instruction that starts the episode with its object gripped"""


def parse_number(instruction: str, unit: str, supported: Sequence[int]) -> int:
    """The integer written right before ``unit`` (or its plural) in ``instruction``."""
    if not isinstance(instruction, str) or not instruction.strip():
        raise ValueError(f"instruction: expected a non-empty string, got {instruction!r}")
    match = re.search(rf"\b(\w+)[\s-]+{unit}s?\b", instruction.lower())
    if match is None:
        raise ValueError(
            f"instruction {instruction!r}: no '<number> {unit}(s)' phrase found; expected a "
            f"count in {list(supported)}"
        )
    token = match.group(1)
    value = int(token) if token.isdigit() else WORDS.get(token)
    if value is None:
        raise ValueError(
            f"instruction {instruction!r}: {token!r} is not a number; expected one of "
            f"{list(supported)} before {unit!r}"
        )
    if value not in supported:
        raise ValueError(
            f"instruction {instruction!r}: {value} {unit}(s) is not supported; expected one of "
            f"{list(supported)}"
        )
    return value


def number_word(n: int) -> str:
    """The English word of a small integer (``2 -> 'two'``)."""
    return NAMES[n]


def starts_held(instruction: str) -> bool:
    """Whether ``instruction`` names its object as already gripped (:data:`HELD`).

    Examples:
        >>> starts_held("put the pot in the gripper on the stove, wait two seconds, ...")
        True
        >>> starts_held("put the pot on the stove, wait two seconds, ...")
        False
    """
    return HELD in instruction.lower()
