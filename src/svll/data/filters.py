"""Named step filters that select each stage's training set.

Each filter is a pure predicate on a :class:`~svll.data.records.Step`, registered by name in
:data:`FILTERS` so a config can select it:

- ``spatial`` (Stage 1): steps whose decision can be read off the current frame. By default
  those whose action verb is ``Pick, Place, Open, Close, Toggle`` or ``TaskCompleted``; a step
  whose ``meta["decidable_from_frame"]`` is a bool uses that flag instead (the built-in
  simulator's expert sets it).
- ``temporal`` (Stage 2): every step.

Neither keeps a step whose ``meta["mistake"]`` is true: a recovery demonstration's deliberate
mistake (``svll sim generate --mistake-rate``) is in the later steps' history, never a target.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from svll.data.records import Step
from svll.errors import ConfigError, DataError

__all__ = ["FILTERS", "SPATIAL_VERBS", "FilterResult", "apply_filter", "spatial", "temporal"]

SPATIAL_VERBS: frozenset[str] = frozenset({"Pick", "Place", "Open", "Close", "Toggle", "TaskCompleted"})
"""Verbs whose choice is visible in the current frame when no expert flag says otherwise."""

_VERB_RE = re.compile(r"^([A-Za-z]+)\([^()]*\)$")


def _verb(step: Step) -> str:
    m = _VERB_RE.match(step.action)
    if m is None:
        raise DataError(
            f"step {step.step} of episode {step.episode_id!r}: action {step.action!r} is not canonical",
            field="action",
        )
    return m.group(1)


def spatial(step: Step) -> bool:
    """Keep a step whose decision is decidable from the current frame.

    Args:
        step: the step.

    Returns:
        ``meta["decidable_from_frame"]`` when it is a bool, else whether the action verb is in
        :data:`SPATIAL_VERBS`.

    Raises:
        DataError: the action is not canonical text.
    """
    if step.meta.get("mistake") is True:
        return False
    flag = step.meta.get("decidable_from_frame")
    if isinstance(flag, bool):
        return flag
    return _verb(step) in SPATIAL_VERBS


def temporal(step: Step) -> bool:
    """Keep every step (Stage 2 trains on the whole trajectory) but a deliberate mistake."""
    return step.meta.get("mistake") is not True


FILTERS: dict[str, Callable[[Step], bool]] = {"spatial": spatial, "temporal": temporal}
"""Filter name -> predicate."""


@dataclass
class FilterResult:
    """The outcome of :func:`apply_filter`.

    Attributes:
        kept: the steps the filter kept, in their original order.
        n_kept: ``len(kept)``.
        n_dropped: how many steps the filter dropped.
        name: the filter's name.
    """

    kept: list[Step]
    n_kept: int
    n_dropped: int
    name: str


def apply_filter(name: str, steps: Iterable[Step]) -> FilterResult:
    """Apply the filter called ``name`` to ``steps``.

    Args:
        name: a key of :data:`FILTERS`.
        steps: the steps.

    Returns:
        The kept steps and the counts.

    Raises:
        ConfigError: unknown filter name (the message lists the known ones).
    """
    pred = FILTERS.get(name)
    if pred is None:
        raise ConfigError(f"unknown filter {name!r}; known filters: {', '.join(sorted(FILTERS))}")
    kept: list[Step] = []
    n = 0
    for s in steps:
        n += 1
        if pred(s):
            kept.append(s)
    return FilterResult(kept=kept, n_kept=len(kept), n_dropped=n - len(kept), name=name)
