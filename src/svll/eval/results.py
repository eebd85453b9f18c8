"""The results JSON of one evaluation run: metrics with intervals, per category, violations, every episode.

Schema (``"schema": "svll.eval.results/1"``)::

    {
      "schema": "svll.eval.results/1",
      "label": "stage3",                  # the row name in reports (default: the policy spec)
      "policy": "hf:runs/stage3", "env": "sim", "seed": 0, "created": "2025-01-01T00:00:00+00:00",
      "config": {"step_limits": {...}, "loop_k": 4, "stop_on_loop": false, ...},
      "n_episodes": 100, "n_actions": 1234,
      "metrics": {"SR": {"value": 0.41, "ci95": [0.32, 0.51], "n": 100, "unit": "episodes",
                         "interval": "wilson"},
                  "SPL": {... "interval": "bootstrap"}, "VAR": {... "unit": "actions"}, "LR": {...}, "CVR": {...}},
      "er_success": {"value": ..., "ci95": [...], "n": 100, "unit": "episodes", "interval": "wilson"},
      "premature_termination": {...},     # svll's: TaskCompleted() while the goal does not hold
      "endings": {"success": 41, "premature_first_action": 2, "premature_after_rejected": 30,
                  "premature_after_accepted": 9, "step_limit": 18, "loop": 0, ...},  # metrics.episode_endings
      "er_metrics": {"success": {...}, "efficiency": {...}, "completeness": {...}},  # where episodes carry them
      "violations": {"invalid_navigation": 3, "repetitive_search": 5, "erroneous_navigation": 0,
                     "failure_to_terminate": 2},
      "per_category": {"search": {"n_episodes", "n_actions", "metrics", "er_success", "violations"}, ...},
      "infra_errors": 0,                  # episodes ended by an infrastructure error, never scored
      "episodes": [EpisodeResult.to_dict(), ...],   # the scored episodes
      "errored_episodes": [...]           # those infrastructure errors, each with its "infra_error"
    }

An episode that ended in an infrastructure error (``infra_error`` set: its policy's backend failed a request
after its retries, recorded under ``on_api_error="record"``) is never the model's failure: it is left out of
``n_episodes``, ``n_actions``, every metric, count and category, and listed in ``errored_episodes`` instead;
``infra_errors`` counts them. Files written before these keys existed have none.

A run imported from another evaluator's files (``svll import-er``: Embodied-Reasoner's ``result.json``)
adds ``"imported": "embodied-reasoner"`` and a ``"note"``; its episodes recorded no world state, so its
``metrics`` and ``violations`` (top level and per category) are ``{}`` and ``er_metrics`` is required.

Every value in ``metrics`` is a fraction in ``[0, 1]``; reports show percentages. Files are written to
a temporary name in the same directory and renamed, so an interrupted write leaves the old file.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from svll.atomic import atomic_write_json, write_with_fallback
from svll.errors import DataError, SvllError
from svll.eval.episode_result import EpisodeResult
from svll.eval.metrics import METRICS, summarize

__all__ = ["SCHEMA", "build_results", "has_paper_metrics", "read_results", "write_results"]

SCHEMA = "svll.eval.results/1"


def build_results(
    episodes: Sequence[EpisodeResult],
    *,
    policy: str,
    env: str,
    seed: int | None = None,
    label: str | None = None,
    config: dict[str, Any] | None = None,
    imported: str | None = None,
    note: str | None = None,
) -> dict[str, Any]:
    """The results document for a run (see the module docstring).

    ``imported`` names the evaluator whose files the episodes came from (they carry no world state, so
    ``metrics`` and ``violations`` are left empty); ``note`` says why, for readers of the file. Episodes ended by
    an infrastructure error are listed apart, never scored (module docstring).

    Raises:
        SvllError: every episode ended in an infrastructure error (nothing to score).
    """
    scored = [e for e in episodes if e.infra_error is None]
    errored = [e for e in episodes if e.infra_error is not None]
    if errored and not scored:
        raise SvllError(f"all {len(errored)} episodes ended in an infrastructure error, so none can be scored; "
                        f"the first: {errored[0].infra_error}")
    summary = summarize(scored, paper_metrics=imported is None)
    return {
        "schema": SCHEMA,
        "label": label or policy,
        "policy": policy,
        "env": env,
        "seed": seed,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        **({"imported": imported} if imported is not None else {}),
        **({"note": note} if note is not None else {}),
        "config": dict(config or {}),
        "n_episodes": summary["n_episodes"],
        "n_actions": summary["n_actions"],
        "metrics": summary["metrics"],
        "er_success": summary["er_success"],
        **({"premature_termination": summary["premature_termination"]} if "premature_termination" in summary else {}),
        **({"endings": summary["endings"]} if "endings" in summary else {}),
        **({"er_metrics": summary["er_metrics"]} if "er_metrics" in summary else {}),
        "violations": summary["violations"],
        "per_category": summary["per_category"],
        "infra_errors": len(errored),
        "episodes": [e.to_dict() for e in scored],
        "errored_episodes": [e.to_dict() for e in errored],
    }


def write_results(results: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write a results document atomically (:func:`svll.atomic.atomic_write_json`).

    Raises:
        OutputError: ``path`` could not be written (a full disk, an unwritable place): the results are
            kept in the temporary folder (else the working directory) and the message says where.
    """
    return write_with_fallback(path, lambda p: atomic_write_json(p, results, indent=1), what="results")


def read_results(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check a results file (errors name the file and the missing field)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"cannot read results: {exc}", file=str(p)) from None
    if not isinstance(doc, dict) or doc.get("schema") != SCHEMA:
        raise DataError(f"not an svll results file (schema {SCHEMA!r} expected)", file=str(p))
    for key in ("label", "n_episodes", "metrics", "violations", "per_category"):
        if key not in doc:
            raise DataError("missing", file=str(p), field=key)
    if doc.get("imported"):
        if "er_metrics" not in doc:
            raise DataError("missing (an imported run carries Embodied-Reasoner's metrics)", file=str(p),
                            field="er_metrics")
        return doc
    for name in METRICS:
        if name not in doc["metrics"]:
            raise DataError("missing", file=str(p), field=f"metrics.{name}")
    return doc


def has_paper_metrics(results: dict[str, Any]) -> bool:
    """Whether a results document (or one of its ``per_category`` blocks) holds the five metrics; an imported
    run's do not."""
    return all(name in results.get("metrics", {}) for name in METRICS)
