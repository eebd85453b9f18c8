"""Check a data file completely and report every problem at once.

Training stops at the first bad record; :func:`validate_file` instead reads the whole file and
collects one :class:`~svll.errors.DataError` per bad record (the first thing wrong with it) and one
per bad image, with counts, so a user fixes a 64k-record file in one pass. It knows three formats:

- an Embodied-Reasoner training file or evaluator transcripts (``.json``: a list of
  ``{"messages", "images"}`` records), through the very reader training uses, with its steps and
  its counts of failed actions by kind, episodes with no executed action, echoes that differ from
  the assistant's text, unanswered last turns and objects the matcher resolved;
- step records (``.jsonl`` whose records have an ``action``);
- preference pairs (``.jsonl`` whose records have ``chosen``).

Every image is opened and fully decoded: a missing file, a corrupt PNG and an image over
``max_image_pixels`` (a decompression bomb) are each reported with the file, record and field.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from svll.actions import parse_action
from svll.data.embodied_reasoner import (
    RecordCounts,
    _load_json,
    as_records,
    convert_record,
    looks_like_task_file,
    record_images,
    task_spec,
)
from svll.data.images import DEFAULT_MAX_IMAGE_PIXELS, check_image
from svll.data.records import PreferencePair, Step, json_line, jsonl_lines
from svll.errors import ActionParseError, DataError

__all__ = ["DEFAULT_MAX_IMAGE_PIXELS", "FORMATS", "ValidationReport", "check_image", "detect_format", "validate_file"]

FORMATS: dict[str, str] = {
    "embodied-reasoner": "an Embodied-Reasoner training file (a JSON list of {messages, images} conversations)",
    "embodied-reasoner-result": "an Embodied-Reasoner evaluator transcript (one result.json conversation)",
    "embodied-reasoner-tasks": "an Embodied-Reasoner test-task file (task specs, no conversations)",
    "steps": "step records JSONL (one {task, images, history, action} per line, as `svll data convert` writes)",
    "pairs": "preference pairs JSONL (as `svll prefs build` writes)",
    "tasks": "an svll task list (tasks.jsonl, as `svll sim generate` writes)",
    "results": "an svll results file (as `svll eval --out` writes)",
    "config": "a YAML config",
}
"""What :func:`detect_format` can tell a file is, each as a phrase for messages."""

_SNIFF_BYTES = 1 << 20


def detect_format(path: str | os.PathLike[str]) -> str | None:
    """What a data file looks like, from its first record: a key of :data:`FORMATS`, or None (unknown).

    Reads at most the first MiB (a multi-gigabyte Embodied-Reasoner file is not loaded), so an
    error message can say "this looks like X" about any file a user passes where another is expected.
    """
    p = Path(path)
    try:
        if p.name.endswith(".gz"):
            import gzip

            with gzip.open(p, "rt", encoding="utf-8") as g:
                text = g.read(_SNIFF_BYTES)
        else:
            with p.open(encoding="utf-8", errors="replace") as f:
                text = f.read(_SNIFF_BYTES)
    except (OSError, EOFError, UnicodeDecodeError):
        return None
    body = text.lstrip()
    decoder = json.JSONDecoder()
    first: Any = None
    try:
        if body.startswith("["):
            rest = body[1:].lstrip()
            first, _ = decoder.raw_decode(rest) if rest and rest[0] != "]" else (None, 0)
            if isinstance(first, dict) and "messages" in first:
                return "embodied-reasoner"
            return "embodied-reasoner-tasks" if looks_like_task_file([first]) else None
        if body.startswith("{"):
            first, _ = decoder.raw_decode(body)
    except ValueError:
        return None
    if not isinstance(first, dict):
        return "config" if p.suffix in (".yaml", ".yml") else None
    if str(first.get("schema", "")).startswith("svll.eval.results/"):
        return "results"
    if "messages" in first:
        return "embodied-reasoner-result"
    if "chosen" in first:
        return "pairs"
    if "action" in first and "images" in first:
        return "steps"
    if "task_id" in first and "instruction" in first:
        return "tasks"
    return None

@dataclass
class ValidationReport:
    """The outcome of :func:`validate_file`.

    Attributes:
        path: the file checked.
        format: ``embodied-reasoner``, ``embodied-reasoner-tasks`` (a test-task file), ``steps`` or ``pairs``.
        n_records: records in the file.
        n_bad_records: records with at least one problem.
        n_images: image references checked.
        n_bad_images: image references that could not be read.
        errors: every problem found, each naming the file, the 0-based record and the field.
        n_steps: for Embodied-Reasoner files, the steps of the records that convert.
        counts: for Embodied-Reasoner files, the turn counts of the records that convert.
    """

    path: str
    format: str
    n_records: int = 0
    n_bad_records: int = 0
    n_images: int = 0
    n_bad_images: int = 0
    errors: list[DataError] = field(default_factory=list)
    n_steps: int = 0
    counts: RecordCounts = field(default_factory=RecordCounts)

    @property
    def ok(self) -> bool:
        """Whether no problem was found."""
        return not self.errors

    def summary(self) -> str:
        """One line of counts."""
        line = (
            f"{self.path} ({self.format}): {self.n_records} records, {self.n_bad_records} bad; "
            f"{self.n_images} images, {self.n_bad_images} unreadable"
        )
        if self.format != "embodied-reasoner":
            return line
        return line + f"; {self.n_steps} steps; {self.counts.summary()}"


def _check_images(
    images: Iterable[str], prefix: str, report: ValidationReport, record: int, max_image_pixels: int
) -> bool:
    return _check_image_fields(
        [(img, f"{prefix}[{j}]") for j, img in enumerate(images)], report, record, max_image_pixels
    )


def _check_image_fields(
    images: list[tuple[str, str]], report: ValidationReport, record: int, max_image_pixels: int
) -> bool:
    ok = True
    for img, where in images:
        report.n_images += 1
        try:
            check_image(img, max_image_pixels=max_image_pixels)
        except DataError as exc:
            report.n_bad_images += 1
            report.errors.append(DataError(exc.reason, file=report.path, record=record, field=where))
            ok = False
    return ok


def _check_actions(fields: dict[str, str | list[str]]) -> None:
    for name, value in fields.items():
        for k, text in enumerate([value] if isinstance(value, str) else value):
            where = name if isinstance(value, str) else f"{name}[{k}]"
            try:
                canonical = parse_action(text).text
            except ActionParseError as exc:
                raise DataError(f"bad action {text!r}: {exc}", field=where) from None
            if canonical != text:
                raise DataError(f"{text!r} is not in canonical form ({canonical!r})", field=where)


def _validate_er_tasks(path: Path, data: list[Any], report: ValidationReport) -> None:
    report.n_records = len(data)
    for i, rec in enumerate(data):
        try:
            task_spec(rec, i, file=str(path))
        except DataError as exc:
            report.errors.append(exc)
            report.n_bad_records += 1


def _validate_er(path: Path, report: ValidationReport, image_root: Path, max_image_pixels: int) -> None:
    loaded = _load_json(path)
    if looks_like_task_file(loaded):
        report.format = "embodied-reasoner-tasks"
        _validate_er_tasks(path, loaded, report)
        return
    data = as_records(loaded, path)
    report.n_records = len(data)
    for i, rec in enumerate(data):
        try:
            steps, counts = convert_record(rec, i, image_root=image_root, check_images=False)
        except DataError as exc:
            report.errors.append(DataError(exc.reason, file=str(path), record=i, field=exc.field))
            report.n_bad_records += 1
            continue
        report.n_steps += len(steps)
        report.counts.add(counts)
        # Field names index the record's own "images" (or "trajectory") list, which is what the user edits.
        paths = [(str(image_root / p), where) for p, where in record_images(rec)[0]]
        report.n_bad_records += not _check_image_fields(paths, report, i, max_image_pixels)


def _validate_jsonl(
    path: Path, report: ValidationReport, parse: Callable[[Any], tuple[list[str], str]], max_image_pixels: int
) -> None:
    base = path.absolute().parent
    for i, line in jsonl_lines(path):
        report.n_records += 1
        try:
            images, prefix = parse(json_line(path, i, line))
        except DataError as exc:
            report.errors.append(DataError(exc.reason, file=str(path), record=i, field=exc.field))
            report.n_bad_records += 1
            continue
        full = [str(p if Path(p).is_absolute() else base / p) for p in images]
        report.n_bad_records += not _check_images(full, prefix, report, i, max_image_pixels)


def _parse_step(obj: Any) -> tuple[list[str], str]:
    s = Step.from_dict(obj)
    _check_actions({"action": s.action, "history": s.history})
    return s.images, "images"


def _parse_pair(obj: Any) -> tuple[list[str], str]:
    p = PreferencePair.from_dict(obj)
    _check_actions({"chosen": p.chosen, "rejected": p.rejected, "prompt.history": p.prompt.history})
    if p.chosen == p.rejected:
        raise DataError("chosen and rejected are the same action", field="rejected")
    return p.prompt.images, "prompt.images"


def _sniff_jsonl(path: Path) -> str:
    return "pairs" if detect_format(path) == "pairs" else "steps"


def validate_file(
    path: str | os.PathLike[str],
    *,
    format: str | None = None,
    image_root: str | os.PathLike[str] | None = None,
    max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
) -> ValidationReport:
    """Check every record and every image of a data file.

    Args:
        path: the file.
        format: ``embodied-reasoner``, ``steps`` or ``pairs``; by default ``.json`` (and ``.json.gz``)
            files are Embodied-Reasoner and ``.jsonl`` files are sniffed from their first record. An
            Embodied-Reasoner file of test tasks (``test_809.json``) is checked as task specs (format
            ``embodied-reasoner-tasks``: scene, task type, query and ``task_metadata.actions`` per record).
        image_root: root of an Embodied-Reasoner file's relative image paths (default: its folder);
            paths may not leave it.
        max_image_pixels: the largest image accepted (width x height).

    Returns:
        The report; ``report.errors`` lists every problem found.

    Raises:
        DataError: the file itself cannot be read or parsed as a whole.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError("file not found", file=str(p))
    fmt = format or ("embodied-reasoner" if p.suffix == ".json" or p.name.endswith(".json.gz") else _sniff_jsonl(p))
    report = ValidationReport(path=str(p), format=fmt)
    if fmt == "embodied-reasoner":
        root = (Path(image_root) if image_root is not None else p.absolute().parent).resolve()
        _validate_er(p, report, root, max_image_pixels)
    elif fmt == "steps":
        _validate_jsonl(p, report, _parse_step, max_image_pixels)
    elif fmt == "pairs":
        _validate_jsonl(p, report, _parse_pair, max_image_pixels)
    else:
        raise DataError(f"unknown format {fmt!r} (embodied-reasoner, steps or pairs)", file=str(p))
    if report.n_records == 0 and not report.errors:
        raise DataError(f"no records: the file is empty (a {fmt} file expected)", file=str(p))
    return report
