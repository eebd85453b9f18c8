"""Seed ranges that keep training and evaluation tasks apart.

A task is ``(seed, category)``. Each split owns a disjoint block of :data:`SPLIT_SIZE` seeds:
``train`` 0-999,999, ``val`` 1,000,000-1,999,999, ``test`` 2,000,000-2,999,999. Generators take a
split and an offset inside it, never a raw seed range, so an evaluation seed cannot end up in
training data by accident: :func:`split_seeds` refuses a range that leaves its split.
"""

from __future__ import annotations

from svll.errors import SvllError

__all__ = ["SPLITS", "SPLIT_SIZE", "split_seeds"]

SPLIT_SIZE = 1_000_000
"""Seeds per split."""

SPLITS: dict[str, int] = {"train": 0, "val": SPLIT_SIZE, "test": 2 * SPLIT_SIZE}
"""Split name -> its first seed."""


TUNING_SPLITS: tuple[str, ...] = ("train", "val")
"""The splits a tool that decides something (a step count, a learning rate, a default) may score on: the test
split is for reporting only, so that a reported figure is never read off tasks that steered the choice."""


def tuning_split(split: str, tool: str) -> str:
    """``split`` if a tuning tool may score on it; the test split is refused.

    Args:
        split: the split the tool was asked to score on.
        tool: the tool's name, for the message.

    Raises:
        SvllError: ``split`` is ``test`` (or unknown).
    """
    if split == "test":
        raise SvllError(f"{tool}: refuses the test split: it tunes, and the test split is for reporting only "
                        "(choose on val tasks; report on a block of test seeds no decision has looked at)")
    if split not in TUNING_SPLITS:
        raise SvllError(f"{tool}: unknown split {split!r}; expected one of {', '.join(TUNING_SPLITS)}")
    return split


def split_seeds(split: str, start: int, count: int) -> range:
    """The task seeds ``start .. start+count-1`` of ``split``.

    Args:
        split: ``train``, ``val`` or ``test``.
        start: the offset inside the split (>= 0).
        count: how many seeds (>= 0).

    Returns:
        The absolute seeds.

    Raises:
        SvllError: unknown split, or a range that does not fit inside the split.
    """
    if split not in SPLITS:
        raise SvllError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    if start < 0 or count < 0 or start + count > SPLIT_SIZE:
        raise SvllError(
            f"seeds {start}..{start + count - 1} do not fit in split {split!r} "
            f"(offsets 0..{SPLIT_SIZE - 1}); splits never share seeds"
        )
    base = SPLITS[split]
    return range(base + start, base + start + count)
