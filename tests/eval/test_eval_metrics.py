"""Metric arithmetic by hand, intervals, key actions, the results JSON and the report."""

from __future__ import annotations

import json

import pytest

from svll.eval.episode_result import EpisodeResult
from svll.eval.metrics import (
    METRICS,
    bootstrap_mean_interval,
    key_actions_from_expert,
    summarize,
    wilson_interval,
)
from svll.eval.results import SCHEMA, build_results, read_results, write_results


def _ep(category, actions, executable, violations, *, success, expert, loop=False, **kw):
    return EpisodeResult(task_id=f"{category}-{len(actions)}", task="t", category=category, actions=actions,
                         raw_outputs=[a or "??" for a in actions], executable=executable, violations=violations,
                         state_keys=["s"] * (len(actions) + 1), success=success, goal_satisfied=success,
                         expert_steps=expert, loop=loop, **kw)


@pytest.fixture
def episodes():
    return [
        _ep("search", ["Navigate(A)", "Navigate(B)", None, "TaskCompleted()"], [True, True, False, True],
            [None, "repetitive_search", None, None], success=True, expert=2),
        _ep("manipulation", ["Navigate(A)", "Pick(X)", "TaskCompleted()"], [True] * 3, [None] * 3, success=True,
            expert=3),
        _ep("manipulation", ["Navigate(A)", "Pick(Y)", "Navigate(B)", "Pick(X)", "Observe()"],
            [True, False, False, True, True], [None, None, "invalid_navigation", None, "failure_to_terminate"],
            success=False, expert=4, loop=True),
        _ep("transport", ["Pick(X)", "TaskCompleted()"], [True, True], [None, None], success=True, expert=3),
    ]


def test_the_five_metrics_by_hand(episodes):
    m = {name: fn(episodes) for name, fn in METRICS.items()}
    assert list(m) == ["SR", "SPL", "VAR", "LR", "CVR"]
    assert m["SR"].value == 3 / 4
    # S_i * l_i / max(p_i, l_i): 2/4, 3/3, 0 (failed), 3/max(2, 3)
    assert m["SPL"].value == pytest.approx((0.5 + 1.0 + 0.0 + 1.0) / 4)
    assert m["VAR"].value == 11 / 14 and m["VAR"].n == 14 and m["VAR"].unit == "actions"
    assert m["LR"].value == 1 / 4 and m["LR"].n == 4 and m["LR"].unit == "episodes"
    assert m["CVR"].value == 3 / 14
    for est in m.values():
        assert 0.0 <= est.low <= est.value <= est.high <= 1.0


def test_wilson_by_hand():
    # p = 3/4, n = 4, z = 1.96: centre (p + z²/2n)/(1 + z²/n) = 0.6275, half-width 0.3269.
    low, high = wilson_interval(3, 4)
    assert low == pytest.approx(0.3006, abs=1e-4) and high == pytest.approx(0.9544, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_bootstrap_is_seeded_and_brackets_the_mean():
    values = [0.0, 0.0, 1.0, 0.5, 0.8, 0.0, 1.0, 0.9]
    a, b = bootstrap_mean_interval(values), bootstrap_mean_interval(values)
    assert a == b
    assert a[0] < sum(values) / len(values) < a[1]
    assert bootstrap_mean_interval([0.7] * 5) == (0.7, 0.7)


def test_per_category_breakdown(episodes):
    s = summarize(episodes)
    assert list(s["per_category"]) == ["search", "manipulation", "transport"]
    man = s["per_category"]["manipulation"]
    assert man["n_episodes"] == 2 and man["n_actions"] == 8
    assert man["metrics"]["SR"]["value"] == 0.5
    assert man["metrics"]["SPL"]["value"] == 0.5
    assert man["metrics"]["VAR"]["value"] == 6 / 8
    assert man["metrics"]["CVR"]["value"] == 2 / 8
    assert man["violations"] == {"invalid_navigation": 1, "repetitive_search": 0, "erroneous_navigation": 0,
                                 "failure_to_terminate": 1}
    assert s["violations"]["repetitive_search"] == 1 and sum(s["violations"].values()) == 3


def test_key_actions_leave_out_the_search():
    expert = ["Navigate(Cabinet)", "Open(Cabinet)", "Navigate(Fridge)", "Open(Fridge)", "Pick(Apple)", "Close(Fridge)",
              "Navigate(Microwave)", "Open(Microwave)", "Place(Microwave)", "Close(Microwave)", "Toggle(Microwave)",
              "TaskCompleted()"]
    assert key_actions_from_expert(expert) == ["Open(Fridge)", "Pick(Apple)", "Close(Fridge)", "Open(Microwave)",
                                               "Place(Microwave)", "Close(Microwave)", "Toggle(Microwave)"]
    assert key_actions_from_expert(["Navigate(CounterTop)", "TaskCompleted()"]) == []


def test_results_json_shape_and_roundtrip(episodes, tmp_path):
    doc = build_results(episodes, policy="expert", env="fake", seed=3, config={"loop_k": 4})
    assert doc["schema"] == SCHEMA and doc["label"] == "expert" and doc["n_episodes"] == 4
    assert set(doc["metrics"]) == {"SR", "SPL", "VAR", "LR", "CVR"}
    for m in doc["metrics"].values():
        assert set(m) == {"value", "ci95", "n", "unit", "interval"} and 0 <= m["value"] <= 1
    assert set(doc["violations"]) == {"invalid_navigation", "repetitive_search", "erroneous_navigation",
                                      "failure_to_terminate"}
    assert set(doc["er_success"]) == {"value", "ci95", "n", "unit", "interval"}
    e = doc["episodes"][0]
    for key in ("task", "category", "actions", "executable", "violations", "success", "steps", "expert_steps", "loop"):
        assert key in e
    path = write_results(doc, tmp_path / "r" / "results.json")
    back = read_results(path)
    assert back["metrics"] == json.loads(json.dumps(doc["metrics"]))
    assert [EpisodeResult.from_dict(d).actions for d in back["episodes"]] == [ep.actions for ep in episodes]


def test_results_write_is_atomic(episodes, tmp_path):
    target = tmp_path / "results.json"
    doc = build_results(episodes, policy="expert", env="fake")
    write_results(doc, target)
    before = target.read_text()
    with pytest.raises(TypeError):
        write_results({**doc, "bad": object()}, target)
    assert target.read_text() == before
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


def test_read_results_names_the_problem(tmp_path):
    from svll.errors import DataError

    bad = tmp_path / "x.json"
    bad.write_text("{not json")
    with pytest.raises(DataError, match="x.json"):
        read_results(bad)
    bad.write_text(json.dumps({"schema": SCHEMA, "label": "a", "n_episodes": 1, "metrics": {}, "violations": {},
                               "per_category": {}}))
    with pytest.raises(DataError, match="metrics.SR"):
        read_results(bad)


def test_report_renders_table_chart_categories_violations(episodes, tmp_path):
    from svll.eval.report import write_report

    a = build_results(episodes, policy="expert", env="fake", label="model A")
    b = build_results(episodes[:2], policy="random", env="fake", label="model B")
    md, png = write_report([a, b], tmp_path / "report.md")
    text = md.read_text()
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| model | N | SR (%) ↑ | SPL (%) ↑ | VAR (%) ↑ | LR (%) ↓ | CVR (%) ↓ |" in text
    assert "| model A | 4 | 75.0 [30.1, 95.4] | 62.5 [" in text
    assert "## manipulation" in text and "## transport" in text and "## Violations" in text
    assert "![metrics](report.png)" in text
    assert "| model B | 7 | 0 (0.0) | 1 (14.3) | 0 (0.0) | 0 (0.0) | 1 (14.3) |" in text


def test_scoring_and_the_runner_import_without_torch():
    import subprocess
    import sys

    code = ("import sys, svll.eval.violations, svll.eval.metrics, svll.eval.runner, svll.eval.policies, "
            "svll.eval.results, svll.eval.environments; print('torch' in sys.modules, 'transformers' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False False"


def test_generic_task_file_errors_name_the_line(tmp_path):
    from svll.errors import DataError
    from svll.eval.environments import read_tasks

    path = tmp_path / "tasks.jsonl"
    path.write_text('{"task_id": "a", "instruction": "Find the Mug.", "category": "search"}\n{"task_id": "b"}\n')
    with pytest.raises(DataError, match=r"record 1.*instruction"):
        read_tasks(str(path))
    path.write_text('{"task_id": "a", "instruction": "x", "category": "search", "colour": 1}\n')
    with pytest.raises(DataError, match="colour"):
        read_tasks(str(path))
    path.write_text('{"task_id": "a", "instruction": "x", "category": "search", "expert_length": 3}\n')
    [task] = read_tasks(str(path))
    assert task.expert_length == 3 and task.spec == {}


# --- paired comparisons ---------------------------------------------------------------------------


def test_mcnemar_exact_by_hand():
    from svll.eval.metrics import mcnemar_exact

    assert mcnemar_exact(0, 0) == 1.0  # no discordant pair: no evidence either way
    assert mcnemar_exact(5, 0) == pytest.approx(2 / 2**5)  # 2 * C(5,0) / 2^5 = 0.0625
    assert mcnemar_exact(6, 1) == pytest.approx(2 * (1 + 7) / 2**7)  # 0.125
    assert mcnemar_exact(10, 2) == pytest.approx(2 * (1 + 12 + 66) / 2**12)  # 0.0386: significant at 5%
    assert mcnemar_exact(2, 10) == mcnemar_exact(10, 2)  # two-sided
    assert mcnemar_exact(3, 3) == 1.0  # 2 * 42/64 > 1 is capped
    assert mcnemar_exact(40, 20) == pytest.approx(0.01353, abs=1e-4)  # a two-sided binomial test, n=60, k=20
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 2)


def test_paired_bootstrap_by_hand():
    from svll.eval.metrics import paired_bootstrap

    assert paired_bootstrap([0.5, 0.2], [0.5, 0.2]) == (0.0, 0.0, 0.0, 1.0)  # every resample is 0 = d
    # Every pair differs by the same 0.25: the interval is that point, and no null resample is as extreme.
    diff, low, high, p = paired_bootstrap([1.0, 0.75, 0.5], [0.75, 0.5, 0.25], resamples=99)
    assert (diff, low, high) == pytest.approx((0.25, 0.25, 0.25)) and p == pytest.approx(1 / 100)
    a, b = [1, 0, 1, 1, 0, 0.5, 1, 0.8], [0, 0, 1, 0, 0, 0.5, 0.2, 0.8]
    diff, low, high, p = paired_bootstrap(a, b)
    assert diff == pytest.approx(sum(x - y for x, y in zip(a, b)) / len(a)) and low <= diff <= high
    assert paired_bootstrap(a, b) == (diff, low, high, p)  # seeded
    back = paired_bootstrap(b, a)  # swapping the rows negates the difference and its interval, same p
    assert back[0] == pytest.approx(-diff) and (back[1], back[2]) == pytest.approx((-high, -low)) and back[3] == p
    assert 0 < p < 1
    with pytest.raises(ValueError, match="same length"):
        paired_bootstrap([1.0], [1.0, 0.0])


def _task(task_id, success, steps=4, expert=2, seed=None):
    return EpisodeResult(task_id=task_id, task="t", category="search", seed=seed, actions=["Observe()"] * steps,
                         success=success, goal_satisfied=success, expert_steps=expert)


def test_paired_comparison_matches_tasks_not_positions():
    from svll.eval.metrics import paired_comparison

    a = [_task("t1", True), _task("t2", True), _task("t3", False), _task("t4", True, steps=2), _task("t5", True)]
    # b lists the tasks in another order, lacks t5 and has one task a did not play.
    b = [_task("t4", False), _task("t3", True), _task("t1", True, steps=8), _task("t2", False), _task("t9", True)]
    c = paired_comparison(a, b)
    assert c["n"] == 4  # t1..t4
    sr = c["SR"]
    assert (sr["wins"], sr["losses"], sr["ties"]) == (2, 1, 1)  # t2, t4 won; t3 lost; t1 both
    assert sr["a"] == pytest.approx(3 / 4) and sr["b"] == pytest.approx(2 / 4) and sr["diff"] == pytest.approx(0.25)
    assert sr["p"] == pytest.approx(1.0)  # 2 * (1 + 3) / 8
    # SPL terms: a = [2/4, 2/4, 0, 2/2], b = [2/8, 0, 2/4, 0]
    spl = c["SPL"]
    assert spl["a"] == pytest.approx(2.0 / 4) and spl["b"] == pytest.approx(0.75 / 4)
    assert spl["diff"] == pytest.approx((2.0 - 0.75) / 4) and spl["ci95"][0] <= spl["diff"] <= spl["ci95"][1]
    assert paired_comparison(a, [_task("x", True)]) is None
    # The same task id under another seed is another task.
    assert paired_comparison([_task("t1", True, seed=1)], [_task("t1", True, seed=2)]) is None


def test_premature_termination_rate():
    from svll.eval.metrics import premature_termination_rate

    early = _ep("search", ["Navigate(A)", "TaskCompleted()"], [True, True], [None, None], success=False, expert=2)
    late = _ep("search", ["Navigate(A)"] * 3, [True] * 3, [None] * 3, success=False, expert=2)
    won = _ep("manipulation", ["Pick(X)", "TaskCompleted()"], [True, True], [None, None], success=True, expert=2)
    rate = premature_termination_rate([early, late, won])
    assert (rate.value, rate.n, rate.unit) == (pytest.approx(1 / 3), 3, "episodes")
    assert summarize([early, late, won])["premature_termination"]["value"] == pytest.approx(1 / 3)


def test_episode_endings_split_premature_ends_by_the_action_before():
    from svll.eval.metrics import ENDINGS, episode_endings
    from svll.eval.report import render_markdown

    def ended(actions, executable, *, success=False, end_reason="task_completed"):
        return _ep("search", actions, executable, [None] * len(actions), success=success, expert=2,
                   end_reason=end_reason)

    eps = [
        ended(["TaskCompleted()"], [True]),                                         # first action
        ended(["Navigate(A)", "TaskCompleted()"], [False, True]),                   # after a rejected one
        ended(["Navigate(A)", "Pick(X)", "TaskCompleted()"], [True, False, True]),  # after a rejected one
        ended(["Navigate(A)", "TaskCompleted()"], [True, True]),                    # after an accepted one
        ended(["Navigate(A)", "TaskCompleted()"], [True, True], success=True),
        ended(["Navigate(A)"] * 3, [False] * 3, end_reason="step_limit"),
        ended(["Navigate(A)"] * 4, [False] * 4, end_reason="repeated_action"),
    ]
    counts = episode_endings(eps)
    assert list(counts) == list(ENDINGS)
    assert counts == {"success": 1, "premature_first_action": 1, "premature_after_rejected": 2,
                      "premature_after_accepted": 1, "step_limit": 1, "loop": 0, "repeated_action": 1,
                      "no_progress": 0}
    assert sum(counts.values()) == len(eps)
    doc = build_results(eps, policy="p", env="sim", seed=0)
    assert doc["endings"] == counts
    text = render_markdown([doc])
    assert "## How the episodes ended" in text
    assert "| p | 7 | 1 | 1 | 2 | 1 | 1 | 1 |" in text  # the loop and no-progress columns are all zero: left out


def test_the_report_counts_endings_from_the_episodes_of_a_file_that_predates_them():
    from svll.eval.report import render_markdown

    eps = [_ep("search", ["Navigate(A)", "TaskCompleted()"], [False, True], [None, None], success=False, expert=2)]
    doc = build_results(eps, policy="old", env="sim", seed=0)
    del doc["endings"]
    assert "| old | 1 | 0 | 1 |" in render_markdown([doc])  # success 0, after a rejected action 1


# --- per-action rates clustered by episode -------------------------------------------------------


def test_var_and_cvr_intervals_resample_episodes_not_actions() -> None:
    from svll.eval.metrics import ratio_bootstrap_interval, valid_action_rate, violation_rate

    # one episode of 10 violating actions among 9 clean ones: an action-level interval would be narrow
    eps = [EpisodeResult(task_id=f"t{i}", task="t", category="search", actions=["Observe()"] * 10,
                         executable=[i != 0] * 10, violations=[("invalid_navigation" if i == 0 else None)] * 10)
           for i in range(10)]
    cvr = violation_rate(eps)
    assert (cvr.value, cvr.n, cvr.unit, cvr.interval) == (0.1, 100, "actions", "cluster-bootstrap")
    low, high = wilson_interval(10, 100)
    assert cvr.high - cvr.low > high - low  # correlated actions: wider than the independent-actions interval
    assert (cvr.low, cvr.high) == ratio_bootstrap_interval([10] + [0] * 9, [10] * 10)
    assert valid_action_rate(eps).value == pytest.approx(0.9)
    # every episode at the same rate: no spread; no actions: (0, 1)
    assert ratio_bootstrap_interval([1, 2], [10, 20]) == pytest.approx((0.1, 0.1))
    assert ratio_bootstrap_interval([], []) == (0.0, 1.0)


def test_paired_ratio_bootstrap_keeps_pairs_and_strata() -> None:
    from svll.eval.metrics import paired_ratio_bootstrap

    a = [(1, 10), (0, 10), (3, 10), (2, 10)]
    b = [(0, 10), (0, 10), (1, 10), (2, 10)]
    diff, low, high, p = paired_ratio_bootstrap(a, b)
    assert diff == pytest.approx(6 / 40 - 3 / 40) and low <= diff <= high and 0 < p <= 1
    assert paired_ratio_bootstrap(a, a)[0] == 0 and paired_ratio_bootstrap(a, a)[3] == 1.0
    # within strata the resampled units keep each stratum's size; the difference itself is the same
    assert paired_ratio_bootstrap(a, b, strata=[0, 0, 1, 1])[0] == pytest.approx(diff)
    with pytest.raises(ValueError, match="one stratum per unit"):
        paired_ratio_bootstrap(a, b, strata=[0])
    with pytest.raises(ValueError, match="same length"):
        paired_ratio_bootstrap(a, b[:2])
