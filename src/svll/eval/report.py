"""Several runs side by side: the paper's Table 1 (Markdown), a PNG chart, per-category tables, violations.

Rows are runs (their ``label``), columns SR, SPL, VAR, LR, CVR in percent with the 95% interval, and
N (episodes). SR, SPL and VAR are better higher; LR and CVR lower. Runs whose episodes carry
Embodied-Reasoner's own metric (``er_metrics``) also get a row in its table (success, efficiency,
completeness), overall and per category. A run imported from Embodied-Reasoner's result files
(``svll import-er``) has no world states, hence none of the five metrics: it appears in the ER tables
only, and the report says so.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from svll.atomic import atomic_open, atomic_write_text
from svll.eval.episode_result import EpisodeResult
from svll.eval.metrics import METRICS, episode_endings, ordered_categories
from svll.eval.results import has_paper_metrics
from svll.eval.violations import VIOLATION_TYPES

__all__ = ["format_p", "paired_table", "render_chart", "render_markdown", "save_figure", "write_report"]

HIGHER_IS_BETTER = {"SR": True, "SPL": True, "VAR": True, "LR": False, "CVR": False}
ER_METRIC_NAMES = ("success", "efficiency", "completeness")
"""Embodied-Reasoner's metrics the report shows (all better higher)."""
_VIOLATION_NAMES = {
    "invalid_navigation": "invalid navigation",
    "repetitive_search": "repetitive search",
    "erroneous_navigation": "erroneous navigation",
    "failure_to_terminate": "failure to terminate",
}


def _cell(m: dict[str, Any]) -> str:
    low, high = m["ci95"]
    return f"{100 * m['value']:.1f} [{100 * low:.1f}, {100 * high:.1f}]"


def _labels(runs: Sequence[dict[str, Any]]) -> list[str]:
    """Row names: each run's label, with a counter where two runs share one."""
    labels, seen = [], {}
    for run in runs:
        label = str(run.get("label") or run.get("policy") or "run")
        seen[label] = seen.get(label, 0) + 1
        labels.append(label if seen[label] == 1 else f"{label} ({seen[label]})")
    return labels


def _metric_table(rows: Sequence[tuple[str, dict[str, Any]]]) -> list[str]:
    arrows = {name: "↑" if HIGHER_IS_BETTER[name] else "↓" for name in METRICS}
    head = "| model | N | " + " | ".join(f"{name} (%) {arrows[name]}" for name in METRICS) + " |"
    lines = [head, "|---|---:|" + "---:|" * len(METRICS)]
    for label, block in rows:
        cells = " | ".join(_cell(block["metrics"][name]) for name in METRICS)
        lines.append(f"| {label} | {block['n_episodes']} | {cells} |")
    return lines


def _er_table(rows: Sequence[tuple[str, dict[str, Any]]]) -> list[str]:
    head = "| model | N | " + " | ".join(f"ER {name} (%) ↑" for name in ER_METRIC_NAMES) + " |"
    lines = [head, "|---|---:|" + "---:|" * len(ER_METRIC_NAMES)]
    for label, block in rows:
        er = block["er_metrics"]
        cells = " | ".join(_cell(er[name]) for name in ER_METRIC_NAMES)
        lines.append(f"| {label} | {er['success']['n']} | {cells} |")
    return lines


ENDING_HEADS: dict[str, str] = {
    "success": "success",
    "premature_first_action": "TaskCompleted() first",
    "premature_after_rejected": "TaskCompleted() after a rejected action",
    "premature_after_accepted": "TaskCompleted() after an accepted action",
    "step_limit": "step limit",
    "loop": "loop",
    "repeated_action": "4th identical action (ER)",
    "no_progress": "3 calls, no step (ER)",
}


def _endings(run: dict[str, Any]) -> dict[str, int] | None:
    """A run's ``endings``, counted from its episodes where the file predates them; ``None`` for an imported run."""
    if run.get("endings"):
        return dict(run["endings"])
    if not has_paper_metrics(run) or not run.get("episodes"):
        return None
    return episode_endings([EpisodeResult.from_dict(e) for e in run["episodes"]])


def _endings_table(rows: Sequence[tuple[str, dict[str, Any]]]) -> list[str]:
    """Episodes per way of ending (:func:`svll.eval.metrics.episode_endings`); an end no row has is left out."""
    keys = [k for k in dict.fromkeys(k for _, run in rows for k in run["endings"])
            if any(run["endings"].get(k, 0) for _, run in rows) or k == "success"]
    out = ["Episodes by how they ended; a premature end (TaskCompleted() while the goal does not hold) by the "
           "action before it.", "",
           "| model | N | " + " | ".join(ENDING_HEADS.get(k, k) for k in keys) + " |",
           "|---|---:|" + "---:|" * len(keys)]
    for label, run in rows:
        out.append(f"| {label} | {run['n_episodes']} | " + " | ".join(str(run["endings"].get(k, 0)) for k in keys) + " |")
    return out


def _imported_note(labels: Sequence[str]) -> str:
    return ("The paper's metrics (SR, SPL, VAR, LR, CVR) and the violations are not available for imported "
            "episodes (read from Embodied-Reasoner's result.json files, which record no world state): "
            f"{', '.join(labels)}, shown in Embodied-Reasoner's tables only.")


def _infra_note(rows: Sequence[tuple[str, dict[str, Any]]]) -> str:
    """Which runs lost episodes to infrastructure errors (not in N, never scored), each with its first error."""
    parts = []
    for label, run in rows:
        first = next((e.get("infra_error") for e in run.get("errored_episodes", []) if e.get("infra_error")), None)
        shown = "" if first is None else f" (first: {first if len(first) <= 200 else first[:197] + '...'})"
        parts.append(f"{label}: {run['infra_errors']}{shown}")
    return ("Not scored: episodes that ended in an infrastructure error (an API request that failed after its "
            "retries, recorded with `--on-api-error record`), left out of N and every metric: " + "; ".join(parts) + ".")


def render_markdown(runs: Sequence[dict[str, Any]], *, chart: str | None = None) -> str:
    """The report as Markdown.

    Args:
        runs: results documents (:func:`svll.eval.results.read_results`).
        chart: the chart's path relative to the report, embedded when given.
    """
    labels = _labels(runs)
    paper = [(label, run) for label, run in zip(labels, runs) if has_paper_metrics(run)]
    imported = [label for label, run in zip(labels, runs) if not has_paper_metrics(run)]
    with_er = [(label, run) for label, run in zip(labels, runs) if run.get("er_metrics")]
    out = ["# Closed-loop evaluation", ""]
    out.append(
        "Values in %, 95% interval in brackets (Wilson for SR and LR; seeded bootstraps over episodes for SPL and, "
        "whole episodes resampled, for the per-action rates VAR and CVR). N = episodes. ↑ higher is better, ↓ lower "
        "is better."
    )
    out += ["", "## Table 1: all tasks", ""]
    if paper:
        out += _metric_table(paper)
    if imported:
        out += ["", _imported_note(imported)]
    errored = [(label, run) for label, run in zip(labels, runs) if run.get("infra_errors")]
    if errored:
        out += ["", _infra_note(errored)]
    if chart:
        out += ["", f"![metrics]({chart})"]
    out += ["", "## Success beside Embodied-Reasoner's success", ""]
    out.append("Premature end: episodes whose last action is TaskCompleted() while the goal does not hold "
               "(svll's metric, not the paper's; Wilson interval).")
    out += ["", "| model | N | SR (%) | ER success (%) | premature end (%) ↓ |", "|---|---:|---:|---:|---:|"]
    for label, run in zip(labels, runs):
        er = run.get("er_success")
        early = run.get("premature_termination")
        sr = _cell(run["metrics"]["SR"]) if has_paper_metrics(run) else "–"
        out.append(f"| {label} | {run['n_episodes']} | {sr} | {_cell(er) if er else '–'} | "
                   f"{_cell(early) if early else '–'} |")
    ended = [(label, {**run, "endings": e}) for label, run in zip(labels, runs) if (e := _endings(run))]
    if ended:
        out += ["", "## How the episodes ended", ""] + _endings_table(ended)
    if with_er:
        out += ["", "## Embodied-Reasoner's metrics", ""]
        out.append(
            "Embodied-Reasoner's own metric of each episode (its evaluator's `metric()`): success; efficiency = "
            "(key actions + 1) / trajectory length on success, else 0; completeness = credited key actions / "
            "all. Means over episodes, 95% interval (Wilson for success, seeded bootstrap for the others)."
        )
        out += [""] + _er_table(with_er)

    categories = ordered_categories([c for run in runs for c in run["per_category"]])
    for category in categories:
        blocks = [(label, run["per_category"][category]) for label, run in zip(labels, runs)
                  if category in run["per_category"]]
        rows = [(label, block) for label, block in blocks if has_paper_metrics(block)]
        er_rows = [(label, block) for label, block in blocks if block.get("er_metrics")]
        out += ["", f"## {category}", ""]
        if rows:
            out += _metric_table(rows)
        if er_rows:
            out += ["", "Embodied-Reasoner's metrics:", ""] if rows else []
            out += _er_table(er_rows)

    if paper:
        out += _violation_table(paper)
    out.append("")
    return "\n".join(out)


def format_p(p: float) -> str:
    """A p-value to two significant digits (``0.0039``, ``0.12``, ``1``), ``<0.001`` below that."""
    return "<0.001" if p < 0.001 else f"{p:.2g}"


def paired_table(comparisons: Sequence[dict[str, Any]]) -> list[str]:
    """Markdown rows of paired comparisons (:func:`svll.eval.metrics.paired_comparison`, each with ``label_a`` and
    ``label_b``): tasks both played, tasks won and lost by A, ΔSR with McNemar's exact p, ΔSPL with its paired
    bootstrap 95% interval and p, ΔCVR with its paired episode-level bootstrap interval and p (where the
    comparison has it). Differences are A - B in percentage points."""
    out = ["| A vs B | tasks | A won / lost | SR A vs B (%) | ΔSR (points) | McNemar p | ΔSPL (points) [95%] | bootstrap p "
           "| ΔCVR (points) [95%] | bootstrap p |",
           "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for c in comparisons:
        sr = c["SR"]
        out.append(f"| {c['label_a']} vs {c['label_b']} | {c['n']} | {sr['wins']} / {sr['losses']} | "
                   f"{100 * sr['a']:.1f} vs {100 * sr['b']:.1f} | {100 * sr['diff']:+.1f} | {format_p(sr['p'])} | "
                   f"{_diff_cells(c['SPL'])} | {_diff_cells(c.get('CVR'))} |")
    return out


def _diff_cells(d: dict[str, Any] | None) -> str:
    """``+1.2 [-0.3, +2.8] | 0.11``: a bootstrap difference in points and its p (``– | –`` when absent)."""
    if d is None:
        return "– | –"
    low, high = d["ci95"]
    return f"{100 * d['diff']:+.1f} [{100 * low:+.1f}, {100 * high:+.1f}] | {format_p(d['p'])}"


def _violation_table(rows: Sequence[tuple[str, dict[str, Any]]]) -> list[str]:
    out = ["", "## Violations", "", "Actions committing each violation (count, and % of all actions).", ""]
    head = "| model | actions | " + " | ".join(_VIOLATION_NAMES[t] for t in VIOLATION_TYPES) + " | total |"
    out += [head, "|---|---:|" + "---:|" * (len(VIOLATION_TYPES) + 1)]
    for label, run in rows:
        n = run.get("n_actions") or sum(b["n_actions"] for b in run["per_category"].values())
        counts = [run["violations"].get(t, 0) for t in VIOLATION_TYPES]
        cells = " | ".join(f"{c} ({100 * c / n:.1f})" if n else str(c) for c in [*counts, sum(counts)])
        out.append(f"| {label} | {n} | {cells} |")
    return out


def _bar_group(ax: Any, series: Sequence[tuple[int, str, Sequence[dict[str, Any] | None]]], ticks: Sequence[str],
               title: str) -> None:
    """One panel of grouped bars with 95% intervals: ``series`` are ``(colour index, label, one metric per tick)``."""
    import numpy as np

    width = 0.8 / max(len(series), 1)
    x = np.arange(len(ticks))
    for j, (colour, label, metrics) in enumerate(series):
        ms = [m or {"value": 0.0, "ci95": [0.0, 0.0]} for m in metrics]
        vals = [100 * m["value"] for m in ms]
        err = [[max(0.0, 100 * (m["value"] - m["ci95"][0])) for m in ms],
               [max(0.0, 100 * (m["ci95"][1] - m["value"])) for m in ms]]
        ax.bar(x - 0.4 + width * (j + 0.5), vals, width, yerr=err, capsize=3, label=label, color=f"C{colour % 10}")
    ax.set_xticks(x, ticks, rotation=20 if len(ticks) > 5 or max(map(len, ticks), default=0) > 12 else 0)
    ax.set_ylim(0, 105)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)


def render_chart(runs: Sequence[dict[str, Any]], path: str | os.PathLike[str]) -> Path:
    """A PNG: the five metrics per run with 95% intervals, Embodied-Reasoner's metrics for the runs that carry
    them, and success per category per run (SR; ER success when no run has SR, as for imported runs only)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = _labels(runs)
    paper = [(i, label, run) for i, (label, run) in enumerate(zip(labels, runs)) if has_paper_metrics(run)]
    with_er = [(i, label, run) for i, (label, run) in enumerate(zip(labels, runs)) if run.get("er_metrics")]
    categories = ordered_categories([c for run in runs for c in run["per_category"]])
    panels: list[tuple[int, list[tuple[int, str, list[Any]]], list[str], str]] = []  # width, series, ticks, title
    if paper:
        ticks = [f"{n} {'↑' if HIGHER_IS_BETTER[n] else '↓'}" for n in METRICS]
        panels.append((5, [(i, label, [run["metrics"][n] for n in METRICS]) for i, label, run in paper], ticks,
                       "All tasks (95% intervals)"))
    if with_er:
        panels.append((3, [(i, label, [run["er_metrics"][n] for n in ER_METRIC_NAMES]) for i, label, run in with_er],
                       [f"ER {n} ↑" for n in ER_METRIC_NAMES], "Embodied-Reasoner's metrics"))
    by, key, metric, title = ((paper, "metrics", "SR", "SR by category") if paper
                              else (with_er, "er_metrics", "success", "ER success by category"))
    panels.append((max(len(categories), 1),
                   [(i, label, [(run["per_category"].get(c) or {}).get(key, {}).get(metric) for c in categories])
                    for i, label, run in by], categories, title))

    fig, axes = plt.subplots(1, len(panels), figsize=(max(6.0, 1.35 * sum(p[0] for p in panels)), 4.6),
                             gridspec_kw={"width_ratios": [p[0] for p in panels]}, squeeze=False)
    for ax, (_, series, ticks, name) in zip(axes[0], panels):
        _bar_group(ax, series, ticks, name)
    axes[0][0].set_ylabel("%")
    legend: dict[str, Any] = {}
    for ax in axes[0]:
        for handle, label in zip(*ax.get_legend_handles_labels()):
            legend.setdefault(label, handle)
    fig.legend(list(legend.values()), list(legend), loc="upper center", ncol=min(len(runs), 5), fontsize=9,
               frameon=False)
    rows = (len(runs) + 4) // 5
    fig.tight_layout(rect=(0, 0, 1, 1 - 0.06 * rows))
    return save_figure(fig, path, dpi=120)


def save_figure(fig: Any, path: str | os.PathLike[str], *, dpi: int = 110) -> Path:
    """Write a matplotlib figure as PNG to ``path`` atomically, then close it (whatever happens)."""
    import matplotlib.pyplot as plt

    try:
        with atomic_open(path, "wb") as f:
            fig.savefig(f, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    return Path(path)


def write_report(
    runs: Sequence[dict[str, Any]], out: str | os.PathLike[str], *, chart: str | os.PathLike[str] | None = None
) -> tuple[Path, Path]:
    """Write the Markdown report and its PNG chart (default: the report's path with ``.png``), atomically.

    Returns:
        ``(markdown_path, chart_path)``.
    """
    md = Path(out)
    png = Path(chart) if chart is not None else md.with_suffix(".png")
    render_chart(runs, png)
    rel = os.path.relpath(png, md.parent) if md.parent.resolve() != Path("/") else str(png)
    text = render_markdown(runs, chart=Path(rel).as_posix())
    atomic_write_text(md, text)
    return md, png
