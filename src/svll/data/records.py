"""Step and preference-pair records, and their JSONL files.

A :class:`Step` is one planner decision ``(I_t, T, h_t, a_t)``: the image(s) seen, the task, the
canonical actions taken so far and the canonical expert action. A :class:`PreferencePair` is a
prompt (a step without its action) with a chosen and a rejected action.

On disk both are JSONL, one record a line, with image paths relative to the directory of the
JSONL file, so a data folder can be moved as a whole. In memory image paths are absolute.
Writes go to a temporary file in the same directory and are renamed into place, so an
interrupted write leaves the previous file intact.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from svll.actions import HISTORY_ACTIONS, HistoryActions
from svll.atomic import atomic_open
from svll.errors import DataError

__all__ = [
    "HISTORY_ACTIONS",
    "HISTORY_FAILED",
    "HistoryActions",
    "PreferencePair",
    "Step",
    "history_failed",
    "json_line",
    "jsonl_lines",
    "read_pairs",
    "read_steps",
    "write_pairs",
    "write_steps",
]

PAIR_SOURCES: tuple[str, ...] = ("rollout", "counterfactual")
HISTORY_FAILED = "history_failed"
"""The :attr:`Step.meta` key listing which of a step's history actions the environment rejected: 0-based
indices into ``history``, ascending. Only an ``attempted`` history holds rejected actions; absent: none."""


def _check(value: Any, kind: type | tuple[type, ...], name: str, what: str) -> Any:
    # bool is an int subclass; a step index of True is a bug, not a number.
    if isinstance(value, bool) and bool not in (kind if isinstance(kind, tuple) else (kind,)):
        raise DataError(f"must be {what}, got {value!r}", field=name)
    if not isinstance(value, kind):
        raise DataError(f"must be {what}, got {type(value).__name__}", field=name)
    return value


def _check_str_list(value: Any, name: str) -> list[str]:
    _check(value, list, name, "a list of strings")
    for i, item in enumerate(value):
        _check(item, str, f"{name}[{i}]", "a string")
    return list(value)


@dataclass
class Step:
    """One decision of an episode.

    Attributes:
        episode_id: the episode this step belongs to.
        step: 0-based index of the step within its episode.
        task: the natural-language instruction ``T``.
        images: the observation ``I_t``: 1-3 image paths (absolute in memory).
        history: canonical texts of the actions before this one, oldest first.
        action: the canonical expert action ``a_t`` (``""`` in a preference-pair prompt).
        thought: the reasoning text that preceded the action in the source data, if any.
        meta: free-form information, e.g. ``source``, ``category``,
            ``decidable_from_frame`` (bool), ``history_failed`` (:data:`HISTORY_FAILED`).
    """

    episode_id: str
    step: int
    task: str
    images: list[str]
    history: list[str]
    action: str
    thought: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    _FIELDS = ("episode_id", "step", "task", "images", "history", "action", "thought", "meta")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict of all fields (lists and meta copied)."""
        return {
            "episode_id": self.episode_id,
            "step": self.step,
            "task": self.task,
            "images": list(self.images),
            "history": list(self.history),
            "action": self.action,
            "thought": self.thought,
            "meta": dict(self.meta),
        }

    @classmethod
    def from_dict(cls, d: Any, *, require_action: bool = True) -> Step:
        """Build a step from a dict, checking every field's type.

        Args:
            d: a dict as written by :meth:`to_dict`; ``thought`` and ``meta`` may be absent.
            require_action: whether ``action`` must be present (a pair's prompt omits it).

        Returns:
            The step.

        Raises:
            DataError: not a dict, a missing or unknown key, or a field of the wrong type
                (``field`` names it).
        """
        if not isinstance(d, dict):
            raise DataError(f"a step must be a JSON object, got {type(d).__name__}")
        unknown = sorted(set(d) - set(cls._FIELDS))
        if unknown:
            raise DataError(f"unknown key(s) {', '.join(map(repr, unknown))}", field=unknown[0])
        required = ["episode_id", "step", "task", "images", "history"]
        if require_action:
            required.append("action")
        for key in required:
            if key not in d:
                raise DataError("missing", field=key)
        images = _check_str_list(d["images"], "images")
        if not images:
            raise DataError("must hold at least one image path", field="images")
        thought = d.get("thought")
        if thought is not None:
            _check(thought, str, "thought", "a string or null")
        return cls(
            episode_id=_check(d["episode_id"], str, "episode_id", "a string"),
            step=_check(d["step"], int, "step", "an integer"),
            task=_check(d["task"], str, "task", "a string"),
            images=images,
            history=_check_str_list(d["history"], "history"),
            action=_check(d.get("action", ""), str, "action", "a string"),
            thought=thought,
            meta=_check_meta(_check(d.get("meta", {}), dict, "meta", "an object"), len(d["history"])),
        )


def _check_meta(meta: dict[str, Any], n_history: int) -> dict[str, Any]:
    """A copy of ``meta``, its :data:`HISTORY_FAILED` checked: ascending indices into a history of ``n_history``."""
    failed = meta.get(HISTORY_FAILED)
    if failed is not None:
        name = f"meta.{HISTORY_FAILED}"
        _check(failed, list, name, "a list of history indices")
        for i, index in enumerate(failed):
            _check(index, int, f"{name}[{i}]", "an integer")
            if not 0 <= index < n_history or (i and index <= failed[i - 1]):
                raise DataError(f"must be ascending indices into the {n_history}-action history, got {failed}",
                                field=name)
    return dict(meta)


def history_failed(step: Step) -> list[int]:
    """Which of ``step.history``'s actions the environment rejected (:data:`HISTORY_FAILED`; ``[]``: none)."""
    return list(step.meta.get(HISTORY_FAILED) or [])


@dataclass
class PreferencePair:
    """A preference pair for Bias-DPO.

    The prompt is stored as a :class:`Step` whose ``action`` is ``""`` (the prompt has no
    action); on disk the prompt's ``action`` key is omitted.

    Attributes:
        prompt: image(s), task and history of the step the pair is about.
        chosen: canonical expert action ``y_w``.
        rejected: canonical violating action ``y_l``.
        violation: the violation type, or ``synthetic:<type>`` for constructed pairs.
        source: ``"rollout"`` or ``"counterfactual"``.
        policy_logp: the sampling policy's log-prob of ``rejected``, if recorded.
    """

    prompt: Step
    chosen: str
    rejected: str
    violation: str
    source: str
    policy_logp: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict; the prompt is a step dict without ``action``."""
        prompt = self.prompt.to_dict()
        del prompt["action"]
        return {
            "prompt": prompt,
            "chosen": self.chosen,
            "rejected": self.rejected,
            "violation": self.violation,
            "source": self.source,
            "policy_logp": self.policy_logp,
        }

    @classmethod
    def from_dict(cls, d: Any) -> PreferencePair:
        """Build a pair from a dict, checking every field.

        Raises:
            DataError: a missing, unknown or mistyped field (``field`` names it, e.g.
                ``prompt.images``).
        """
        if not isinstance(d, dict):
            raise DataError(f"a preference pair must be a JSON object, got {type(d).__name__}")
        keys = ("prompt", "chosen", "rejected", "violation", "source", "policy_logp")
        unknown = sorted(set(d) - set(keys))
        if unknown:
            raise DataError(f"unknown key(s) {', '.join(map(repr, unknown))}", field=unknown[0])
        for key in keys[:5]:
            if key not in d:
                raise DataError("missing", field=key)
        try:
            prompt = Step.from_dict(d["prompt"], require_action=False)
        except DataError as exc:
            sub = f"prompt.{exc.field}" if exc.field else "prompt"
            raise DataError(exc.reason, field=sub) from None
        if prompt.action:
            raise DataError("a prompt holds no action", field="prompt.action")
        for key in ("chosen", "rejected", "violation"):
            _check(d[key], str, key, "a string")
            if not d[key]:
                raise DataError("must not be empty", field=key)
        source = _check(d["source"], str, "source", "a string")
        if source not in PAIR_SOURCES:
            raise DataError(f"must be one of {', '.join(PAIR_SOURCES)}, got {source!r}", field="source")
        logp = d.get("policy_logp")
        if logp is not None:
            logp = float(_check(logp, (int, float), "policy_logp", "a number or null"))
        return cls(prompt, d["chosen"], d["rejected"], d["violation"], source, logp)


def _rel_images(images: Iterable[str], base: Path) -> list[str]:
    return [Path(os.path.relpath(Path(p).absolute(), base)).as_posix() for p in images]


def _abs_images(images: Iterable[str], base: Path) -> list[str]:
    return [str(p if Path(p).is_absolute() else (base / p).resolve()) for p in images]


T = TypeVar("T")


def jsonl_lines(path: str | os.PathLike[str]) -> list[tuple[int, str]]:
    """The non-blank lines of a JSONL file as ``(0-based line index, text)``.

    Raises:
        DataError: the file is missing or unreadable (naming it).
    """
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise DataError("file not found", file=str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read: {exc}", file=str(path)) from None
    return [(i, line) for i, line in enumerate(lines) if line.strip()]


def json_line(path: str | os.PathLike[str], index: int, line: str) -> Any:
    """Parse one JSONL line; a malformed one is a :class:`DataError` naming the file and line."""
    try:
        return json.loads(line)
    except json.JSONDecodeError as exc:
        raise DataError(f"malformed JSON: {exc.msg} (column {exc.colno})", file=str(path), record=index) from None


def _read_jsonl(path: str | os.PathLike[str], parse: Callable[[Any, Path], T]) -> list[T]:
    path = Path(path)
    base = path.absolute().parent
    out: list[T] = []
    for i, line in jsonl_lines(path):
        obj = json_line(path, i, line)
        try:
            out.append(parse(obj, base))
        except DataError as exc:
            raise DataError(exc.reason, file=str(path), record=i, field=exc.field) from None
    return out


def _write_jsonl(rows: Iterable[dict[str, Any]], path: str | os.PathLike[str]) -> None:
    with atomic_open(path) as f:
        for row in rows:
            f.write(json.dumps(row, ensure_ascii=False) + "\n")


def read_steps(path: str | os.PathLike[str]) -> list[Step]:
    """Read steps from a JSONL file; image paths come back absolute.

    Args:
        path: the JSONL file; relative image paths in it are relative to its directory.

    Returns:
        The steps, in file order (blank lines are ignored).

    Raises:
        DataError: unreadable file, malformed line or invalid field, naming the file, the
            0-based line index and the field.
    """

    def parse(obj: Any, base: Path) -> Step:
        s = Step.from_dict(obj)
        s.images = _abs_images(s.images, base)
        return s

    return _read_jsonl(path, parse)


def write_steps(steps: Iterable[Step], path: str | os.PathLike[str]) -> None:
    """Write steps as JSONL atomically, image paths relative to the file's directory.

    Args:
        steps: the steps.
        path: the output file (its directory is created if missing).
    """
    base = Path(path).absolute().parent

    def rows() -> Iterable[dict[str, Any]]:
        for s in steps:
            d = s.to_dict()
            d["images"] = _rel_images(s.images, base)
            yield d

    _write_jsonl(rows(), path)


def read_pairs(path: str | os.PathLike[str]) -> list[PreferencePair]:
    """Read preference pairs from JSONL; prompt image paths come back absolute.

    Raises:
        DataError: as :func:`read_steps`.
    """

    def parse(obj: Any, base: Path) -> PreferencePair:
        p = PreferencePair.from_dict(obj)
        p.prompt.images = _abs_images(p.prompt.images, base)
        return p

    return _read_jsonl(path, parse)


def write_pairs(pairs: Iterable[PreferencePair], path: str | os.PathLike[str]) -> None:
    """Write preference pairs as JSONL atomically, image paths relative to the file."""
    base = Path(path).absolute().parent

    def rows() -> Iterable[dict[str, Any]]:
        for p in pairs:
            d = p.to_dict()
            d["prompt"]["images"] = _rel_images(p.prompt.images, base)
            yield d

    _write_jsonl(rows(), path)
