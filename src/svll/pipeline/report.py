"""The pipeline's ``report.md``: findings, paired comparisons, Table 1 and the rest, training, preferences,
steps; loss curves; ``comparisons.json``.

Rows play the same held-out tasks, so two rows are compared on the pairs (:func:`paired_comparisons`):
McNemar's exact test for SR, a seeded paired bootstrap for SPL (:func:`svll.eval.metrics.paired_comparison`),
significant at :data:`ALPHA`. The findings state each key comparison's verdict and the ordering of the
stages as it came (:func:`stage_ordering`). Results without episodes fall back to comparing 95% intervals.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from svll.atomic import atomic_write_json, atomic_write_text
from svll.config.pipeline import ROWS, PipelineConfig
from svll.eval.episode_result import EpisodeResult
from svll.eval.metrics import BOOTSTRAP_RESAMPLES, paired_comparison
from svll.eval.report import format_p, paired_table, save_figure
from svll.pipeline.steps import PipelineStep, RunLayout, duration, read_json


class PipelineView(Protocol):
    """What the report reads of a run (:class:`svll.pipeline.recipe.Pipeline` has it; the report does not
    import the recipe, which imports the report)."""

    cfg: PipelineConfig
    layout: RunLayout
    command: str | None
    stages: Mapping[str, Any]
    rows: Sequence[str]
    steps: Sequence[PipelineStep]
    rounds: Sequence[int]

__all__ = ["ALPHA", "COMPARISONS", "COMPARISONS_FILENAME", "findings", "likelihood_table", "paired_comparisons", "round_table",
           "stage_ordering", "write_pipeline_report"]

ALPHA = 0.05
"""Significance level of the paired tests (each test on its own; no correction for several comparisons)."""

COMPARISONS: tuple[tuple[str, str], ...] = (
    ("stage2", "direct_stage2"), ("stage3", "stage2"), ("stage3", "stage3_dpo"), ("stage3_dpo", "stage2"),
    ("stage2", "stage1"), ("stage2", "stage2_blank"), ("stage2", "base"),
)
"""The key comparisons (row A, row B) of the report's paired table, where both rows ran."""

ORDERED_ROWS: tuple[str, ...] = ("base", "stage1", "stage2", "direct_stage2", "stage3", "stage3_dpo")
"""The rows whose ordering the report states (the stages and the base they start from)."""

COMPARISONS_FILENAME = "comparisons.json"


_STAGE_LABELS = {"stage1": "SVLL-Stage 1", "stage2": "SVLL-Stage 2", "direct_stage2": "Direct Stage 2",
                 "stage3": "SVLL-Stage 3", "stage3_dpo": "SVLL-Stage 3, plain DPO"}


def _episodes(runs: dict[str, dict[str, Any]]) -> dict[str, list[EpisodeResult]]:
    return {k: [EpisodeResult.from_dict(e) for e in r.get("episodes", [])] for k, r in runs.items()}


def _labelled(a: str, b: str, c: dict[str, Any]) -> dict[str, Any]:
    return {"a": a, "b": b, "label_a": ROWS[a].label, "label_b": ROWS[b].label, **c}


def paired_comparisons(runs: dict[str, dict[str, Any]],
                       episodes: dict[str, list[EpisodeResult]] | None = None) -> list[dict[str, Any]]:
    """The key comparisons (:data:`COMPARISONS`) of the rows present that share tasks, each
    :func:`~svll.eval.metrics.paired_comparison` plus ``a``, ``b`` (row keys) and their labels."""
    eps = episodes if episodes is not None else _episodes(runs)
    out = []
    for a, b in COMPARISONS:
        if a in runs and b in runs and (c := paired_comparison(eps[a], eps[b])) is not None:
            out.append(_labelled(a, b, c))
    return out


def stage_ordering(runs: dict[str, dict[str, Any]],
                   episodes: dict[str, list[EpisodeResult]] | None = None) -> dict[str, Any] | None:
    """The stages' rows (:data:`ORDERED_ROWS` present) by SR, highest first (ties: SPL, then report order),
    and every pair whose SR differs significantly on the tasks both played (McNemar's exact test).

    Returns:
        ``None`` with fewer than two such rows, else ``{"rows": [key, ...], "SR": {key: value},
        "above": [{"a", "b", "wins", "losses", "p"}, ...]}`` (``a`` significantly above ``b``) and
        ``"tests"``: how many pairs were tested.
    """
    eps = episodes if episodes is not None else _episodes(runs)
    keys = [k for k in ORDERED_ROWS if k in runs and eps.get(k)]
    if len(keys) < 2:
        return None
    order = sorted(keys, key=lambda k: (-runs[k]["metrics"]["SR"]["value"], -runs[k]["metrics"]["SPL"]["value"],
                                        ORDERED_ROWS.index(k)))
    above, tests = [], 0
    for i, a in enumerate(order):
        for b in order[i + 1:]:
            c = paired_comparison(eps[a], eps[b])
            if c is None:
                continue
            tests += 1
            sr = c["SR"]
            if sr["p"] < ALPHA and sr["wins"] > sr["losses"]:
                above.append({"a": a, "b": b, "wins": sr["wins"], "losses": sr["losses"], "p": sr["p"]})
    return {"rows": order, "SR": {k: runs[k]["metrics"]["SR"]["value"] for k in order}, "above": above,
            "tests": tests}


def _ordering_sentence(ordering: dict[str, Any]) -> str:
    rows, sr = ordering["rows"], ordering["SR"]
    chain = ROWS[rows[0]].label + f" {100 * sr[rows[0]]:.1f}%"
    for prev, k in zip(rows, rows[1:]):
        chain += f" {'>' if sr[prev] > sr[k] else '='} {ROWS[k].label} {100 * sr[k]:.1f}%"
    text = f"The stages by SR: {chain}."
    if not ordering["above"]:
        return text + (f" No row is significantly above another (McNemar p < {ALPHA} on the same tasks, "
                       f"{ordering['tests']} pairs tested): the order is within chance.")
    groups: dict[str, list[str]] = {}
    for pair in ordering["above"]:
        groups.setdefault(pair["a"], []).append(ROWS[pair["b"]].label)
    parts = [f"{ROWS[a].label} above {_and(bs)}" for a, bs in groups.items()]
    return (text + f" Significantly (McNemar p < {ALPHA} on the same tasks; {ordering['tests']} pairs tested, "
            f"no correction): {'; '.join(parts)}; every other difference is within chance.")


def _and(names: list[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _stage_label(name: str) -> str:
    if name.startswith("stage3_round"):
        return f"SVLL-Stage 3, round {name[len('stage3_round'):]}"
    return _STAGE_LABELS.get(name, name)


def round_table(runs: dict[str, dict[str, Any]], markers: dict[str, dict[str, Any]], rounds: Sequence[int]) -> list[str]:
    """The preference rounds (svll extension), a row per round: Stage 3 itself is round 1 (pairs from Stage 2),
    round k's pairs come from round k-1's policy. SR, CVR and premature ends on the held-out tasks."""
    out = ["## Preference rounds (svll extension)", "",
           "Round 1 is Stage 3 (pairs from the Stage-2 policy); round k rolls out round k-1's policy on fresh "
           "tasks, keeps its own violations as pairs and trains the same adapter further (reference: Stage 2, "
           "adapter off). Held-out test tasks, as in Table 1.", "",
           "| round | rolled out | pairs (rollout + counterfactual) | its violation rate while sampling | "
           "B-DPO steps, loss first → last | SR (%) | CVR (%) | premature end (%) |",
           "|---|---|---:|---:|---:|---:|---:|---:|"]
    steps = [("prefs", "stage3"), *((f"prefs_round{r}", f"stage3_round{r}") for r in rounds)]
    for k, (prefs, stage) in enumerate(steps, 1):
        p = markers.get(prefs, {}).get("summary", {})
        t = markers.get(stage, {}).get("summary", {})
        run = runs.get(stage)
        pairs = f"{p.get('pairs', '–')} ({p.get('rollout', '–')} + {p.get('counterfactual', '–')})"
        rate = f"{100 * p['policy_violation_rate']:.1f}%" if "policy_violation_rate" in p else "–"
        loss = (f"{t.get('global_step', '–')}, {t['loss_first']:.3f} → {t['loss_last']:.3f}" if "loss_first" in t
                else str(t.get("global_step", "–")))
        cells = ["–", "–", "–"]
        if run:
            early = run.get("premature_termination")
            cells = [_pct(run["metrics"]["SR"]), _pct(run["metrics"]["CVR"]), _pct(early) if early else "–"]
        who = _stage_label(p.get("policy", "stage2" if k == 1 else f"stage3_round{k - 1}"))
        out.append(f"| {k} | {who} | {pairs} | {rate} | {loss} | {' | '.join(cells)} |")
    return out


def _pct(m: dict[str, Any]) -> str:
    low, high = m["ci95"]
    return f"{100 * m['value']:.1f}% [{100 * low:.1f}, {100 * high:.1f}]"


def _compare(a: dict[str, Any], b: dict[str, Any]) -> str:
    """``higher``/``lower`` when the 95% intervals do not overlap, else ``overlap`` (results without episodes)."""
    if a["ci95"][0] > b["ci95"][1]:
        return "higher"
    if a["ci95"][1] < b["ci95"][0]:
        return "lower"
    return "overlap"


def _p(p: float) -> str:
    """``p = 0.039``, or ``p < 0.001``."""
    text = format_p(p)
    return f"p {text[0]} {text[1:]}" if text.startswith("<") else f"p = {text}"


def _paired_verdict(c: dict[str, Any]) -> str:
    """``higher``/``lower`` when McNemar's test on the pairs is significant, else ``same``."""
    sr = c["SR"]
    if sr["p"] >= ALPHA or sr["wins"] == sr["losses"]:
        return "same"
    return "higher" if sr["wins"] > sr["losses"] else "lower"


def _evidence(c: dict[str, Any]) -> str:
    sr, spl = c["SR"], c["SPL"]
    low, high = spl["ci95"]
    return (f"SR {100 * sr['a']:.1f}% vs {100 * sr['b']:.1f}% on the same {c['n']} tasks ({sr['wins']} won, "
            f"{sr['losses']} lost; McNemar {_p(sr['p'])}), SPL {100 * spl['diff']:+.1f} points "
            f"[{100 * low:+.1f}, {100 * high:+.1f}] (paired bootstrap {_p(spl['p'])})")


_NAMES = {("stage3", "stage2"): ("Stage 3 (LoRA + Bias-DPO)", "Stage 2"),
          ("stage3", "stage3_dpo"): ("Stage 3 with Bias-DPO", "Stage 3 with plain DPO"),
          ("stage2", "direct_stage2"): ("Stage 2 after Stage 1", "Direct Stage 2 (no Stage 1, equal steps)"),
          ("stage2", "stage1"): ("Stage 2", "Stage 1 alone"),
          ("stage2", "base"): ("Stage 2", "the zero-shot base")}


def findings(runs: dict[str, dict[str, Any]]) -> list[str]:
    """Plain statements the table supports, honest either way: rows that played the same tasks are judged on
    the pairs (McNemar's exact test for SR, significant at :data:`ALPHA`); rows without episodes by
    non-overlapping 95% intervals."""
    sr = {k: r["metrics"]["SR"] for k, r in runs.items()}
    eps = _episodes(runs)
    out: list[str] = []
    trained = [k for k in ("stage1", "stage2", "stage3", "direct_stage2") if k in sr]
    if trained:
        best = max(trained, key=lambda k: sr[k]["value"])
        line = f"Best trained row: {ROWS[best].label}, SR {_pct(sr[best])}."
        if "random" in sr:
            c = paired_comparison(eps[best], eps["random"])
            verdict = _paired_verdict(c) if c is not None else _compare(sr[best], sr["random"])
            how = f" (McNemar {_p(c['SR']['p'])} on the same {c['n']} tasks)" if c is not None else ""
            line += (f" The random policy's SR is {_pct(sr['random'])}{how}: "
                     + ("the model learned far more than chance." if verdict == "higher"
                        else "not clearly above chance — this run shows plumbing, not learning."))
        out.append(line)
        if "expert_history" in sr:
            cap = sr["expert_history"]["value"]
            share = f" {ROWS[best].label} reaches {sr[best]['value'] / cap:.0%} of that." if cap > 0 else ""
            out.append(f"With exactly a policy's inputs (the current frames and the action list) the expert's "
                       f"strategy reaches SR {_pct(sr['expert_history'])}; the full expert's success also rests on "
                       f"what earlier frames showed.{share}")
    for (a, b), (name_a, name_b) in _NAMES.items():
        if a not in sr or b not in sr:
            continue
        c = paired_comparison(eps[a], eps[b])
        if c is not None:
            verdict, evidence = _paired_verdict(c), _evidence(c)
            unclear = f"{name_a} does not clearly beat {name_b} in this setting: {evidence}: within chance."
        else:
            verdict = _compare(sr[a], sr[b])
            evidence = f"SR {_pct(sr[a])} vs {_pct(sr[b])}"
            diff = 100 * (sr[a]["value"] - sr[b]["value"])
            unclear = (f"{name_a} does not clearly beat {name_b} in this setting: {evidence} ({diff:+.1f} points, "
                       "the 95% intervals overlap).")
        if verdict == "higher":
            text = f"{name_a} beats {name_b}: {evidence}."
        elif verdict == "lower":
            text = f"{name_a} does not beat {name_b}; it is worse: {evidence}."
        else:
            text = unclear
        if a == "stage3":
            cvr = runs[a]["metrics"]["CVR"], runs[b]["metrics"]["CVR"]
            text += f" CVR {_pct(cvr[0])} vs {_pct(cvr[1])}"
            d = c.get("CVR") if c is not None else None
            text += (f" (difference {100 * d['diff']:+.1f} points [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}], "
                     f"episode-level paired bootstrap {_p(d['p'])})." if d else ".")
        out.append(text)
    round_keys = sorted((k for k in sr if k.startswith("stage3_round")), key=lambda k: int(k[len("stage3_round"):]))
    for key in round_keys:
        k = int(key[len("stage3_round"):])
        prev = "stage3" if k == 2 else f"stage3_round{k - 1}"
        if prev in sr:
            c = paired_comparison(eps[key], eps[prev])
            if c is not None:
                how = {"higher": "higher", "lower": "lower", "same": "not clearly different"}[_paired_verdict(c)]
                evidence = _evidence(c)
            else:
                how = {"higher": "higher", "lower": "lower",
                       "overlap": "not clearly different (intervals overlap)"}[_compare(sr[key], sr[prev])]
                evidence = f"SR {_pct(sr[key])} vs {_pct(sr[prev])}"
            out.append(f"Preference round {k} vs round {k - 1}: {how}: {evidence}; CVR "
                       f"{_pct(runs[key]['metrics']['CVR'])} vs {_pct(runs[prev]['metrics']['CVR'])}.")
    if "stage2" in sr and "stage2_blank" in sr:
        c = paired_comparison(eps["stage2"], eps["stage2_blank"])
        verdict = _paired_verdict(c) if c is not None else _compare(sr["stage2"], sr["stage2_blank"])
        how = (f" ({c['SR']['wins']} tasks lost to the blanking, {c['SR']['losses']} won; McNemar {_p(c['SR']['p'])})"
               if c is not None else "")
        out.append(f"Fed a blank frame, the Stage-2 policy's SR goes from {_pct(sr['stage2'])} to "
                   f"{_pct(sr['stage2_blank'])}{how}: " + ("the model uses the image." if verdict == "higher"
                                                           else "no clear drop — the image is not shown to matter here."))
    ordering = stage_ordering(runs, eps)
    if ordering is not None:
        out.append(_ordering_sentence(ordering))
    return out


def likelihood_table(doc: dict[str, Any]) -> list[str]:
    """The expert's log-likelihood on held-out val expert steps per model, and its change from Stage 2 (the
    likelihood displacement the paper says standard DPO causes and Bias-DPO prevents)."""
    lo, hi = doc["seeds"][0], doc["seeds"][-1]
    out = ["## Expert likelihood (displacement)", "",
           f"log π(expert action | prompt), summed over the action's tokens, on {doc['steps']} expert steps of "
           f"{doc['episodes']} val-split episodes (seeds {lo}..{hi}), teacher-forced. Δ: the mean change from "
           "SVLL-Stage 2 in nats per step; lower: the share of steps whose expert action lost probability.", "",
           "| model | mean log-lik. | Δ vs Stage 2 | lower |", "|---|---:|---:|---:|"]
    for name, m in doc["models"].items():
        delta = "–" if name == "stage2" else f"{m['delta']:+.3f}"
        lower = "–" if name == "stage2" else f"{100 * m['lower_share']:.0f}%"
        out.append(f"| {_stage_label(name)} | {m['mean']:.3f} | {delta} | {lower} |")
    return out


def _loss_curves(stage_reports: dict[str, dict[str, Any]], path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = {k: r for k, r in stage_reports.items() if r.get("losses")}
    if not shown:
        return None
    fig, axes = plt.subplots(1, len(shown), figsize=(4.2 * len(shown), 3.4), squeeze=False)
    for ax, (name, report) in zip(axes[0], shown.items()):
        losses = report["losses"]
        steps = [e.get("step", i) for i, e in enumerate(losses)]
        ax.plot(steps, [e["loss"] for e in losses], label="loss")
        if any("loss/dpo" in e for e in losses):
            ax.plot(steps, [e.get("loss/dpo", float("nan")) for e in losses], label="loss/dpo")
            ax.legend(fontsize=8)
        ax.set_title(_stage_label(name))
        ax.set_xlabel("optimizer step")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("training loss")
    fig.tight_layout()
    return save_figure(fig, path)


def write_pipeline_report(pipeline: PipelineView) -> Path:
    """``report.md`` (+ ``report.png``, ``loss_curves.png``): findings, paired comparisons, Table 1 and the rest,
    training, preferences; ``comparisons.json``: the paired comparisons and the stages' ordering."""
    from svll.eval.report import write_report
    from svll.eval.results import read_results
    from svll.preferences import format_summary

    lay, cfg = pipeline.layout, pipeline.cfg
    root = lay.root
    runs = {k: read_results(lay.eval(k)) for k in pipeline.rows}
    md_path = root / "report.md"
    write_report(list(runs.values()), md_path)  # Table 1, chart, categories, violations
    evaluation = md_path.read_text(encoding="utf-8")
    markers = {s.name: read_json(lay.marker(s.name)) or {} for s in pipeline.steps if s.name != "report"}
    rounds = list(pipeline.rounds)
    stage_reports = {n: read_json(lay.stage(n) / "train_report.json") or {}
                     for n in ("stage1", "stage2", "direct_stage2", "stage3", "stage3_dpo",
                               *(f"stage3_round{k}" for k in rounds))
                     if n in markers}

    out = [f"# svll pipeline report: {root}", ""]
    if pipeline.command:
        out += [f"Command: `{pipeline.command}`", ""]
    data_sum = markers.get("data", {}).get("summary", {})
    tasks_sum = markers.get("eval_tasks", {}).get("summary", {})
    base_sum = markers.get("base", {}).get("summary", {})
    out += [
        f"Model: {base_sum.get('line', cfg.model.name_or_path or cfg.model.size)}. "
        f"Training data: {data_sum.get('line', '')}. Evaluation: {tasks_sum.get('line', '')} — never trained on "
        f"(test-split seeds); frames {cfg.data.image_size} px, perturbation rate {cfg.data.perturb_rate}, "
        f"decoding {'free' if cfg.eval.free_decoding else 'constrained to the action grammar'}, "
        f"{'greedy' if cfg.eval.temperature == 0 else f'temperature {cfg.eval.temperature}'}.",
        "", "## Findings", "",
    ]
    out += [f"- {line}" for line in findings(runs)] + [""]
    episodes = _episodes(runs)
    comparisons = paired_comparisons(runs, episodes)
    if comparisons:
        out += ["## Paired comparisons", "",
                "Every row played the same held-out tasks, so rows are compared task by task: A won / lost counts "
                "the tasks A solved and B did not, and the reverse; McNemar's exact test on those discordant tasks "
                "judges ΔSR, a paired bootstrap over tasks (seeded) ΔSPL. Differences are A − B in points; "
                f"significant below p = {ALPHA}.", ""]
        out += paired_table(comparisons) + [""]
    atomic_write_json(root / COMPARISONS_FILENAME, {
        "schema": "svll.pipeline.comparisons/1", "alpha": ALPHA, "resamples": BOOTSTRAP_RESAMPLES,
        "comparisons": comparisons, "ordering": stage_ordering(runs, episodes)})
    # The evaluation report, one heading level down.
    for line in evaluation.splitlines():
        out.append("#" + line if line.startswith("#") else line)

    out += ["", "## Training", "", "![training losses](loss_curves.png)", ""]
    out += ["| stage | starts from | training examples | optimizer steps | loss first → last | held-out next-action accuracy | time |",
            "|---|---|---:|---:|---:|---:|---:|"]
    for name, report in stage_reports.items():
        c = pipeline.stages[name]
        losses = [e for e in report.get("losses", []) if isinstance(e.get("loss"), (int, float))]
        loss = f"{losses[0]['loss']:.3f} → {losses[-1]['loss']:.3f}" if losses else "–"
        ev = report.get("eval")
        acc = f"{ev['action_accuracy']:.3f} ({ev['n']} steps)" if ev else "–"
        data = report.get("data", {})
        n_train = data.get("train_steps", data.get("pairs", "–"))
        start = Path(c.model.name_or_path).name
        if getattr(getattr(c, "lora", None), "init_adapter", None):
            start = f"{start} + adapter {Path(c.lora.init_adapter).name}"
        out.append(f"| {_stage_label(name)} | {start} | {n_train} | {report.get('train', {}).get('global_step', '–')} | "
                   f"{loss} | {acc} | {duration(float(markers[name].get('seconds', 0)))} |")
    _loss_curves(stage_reports, root / "loss_curves.png")

    summary = read_json(lay.prefs / "summary.json")
    if summary:
        out += ["", "## Preference pairs (Stage 3 data)", "",
                f"Rolled out from SVLL-Stage 2 with temperature {cfg.prefs.temperature} on {cfg.prefs.split}-split tasks "
                f"(continuing with the {cfg.prefs.continue_with}'s action; "
                f"{summary.get('history_actions', 'attempted')} actions in the history); counterfactual fill "
                f"{'on' if cfg.prefs.counterfactual else 'off'} — pairs synthesised from expert states are counted "
                "apart from the policy's own violations."
                + (" Pair types: the paper's four plus premature_termination (TaskCompleted() before the goal "
                   "holds), an svll extension (prefs.premature_termination: true; false gives the paper's four)."
                   if cfg.prefs.premature_termination else " Pair types: the paper's four."),
                "", "```", format_summary(summary), "```"]

    likelihood = read_json(lay.likelihood) if "likelihood" in markers else None
    if likelihood:
        out += ["", *likelihood_table(likelihood)]
    if rounds:
        out += ["", *round_table(runs, markers, rounds)]

    out += ["", "## Steps", "", "| step | time | finished (UTC) |", "|---|---:|---|"]
    for name, marker in markers.items():
        out.append(f"| {name} | {duration(float(marker.get('seconds', 0)))} | {marker.get('finished', '–')} |")
    total = sum(float(m.get("seconds", 0)) for m in markers.values())
    out += [f"| all steps | {duration(total)} | |", ""]
    atomic_write_text(md_path, "\n".join(out))
    return md_path

