"""The pipeline report's paired comparisons, its findings and the stages' ordering, on made-up rows."""

from __future__ import annotations

import pytest

from svll.eval.episode_result import EpisodeResult
from svll.eval.results import build_results
from svll.pipeline.report import findings, paired_comparisons, stage_ordering

N = 40


def _row(successes: set[int], label: str, n: int = N) -> dict:
    episodes = [EpisodeResult(task_id=f"t{i}", task="t", category="search", seed=i, actions=["Observe()"] * 4,
                              executable=[True] * 4, violations=[None] * 4, state_keys=["s"] * 5,
                              success=i in successes, goal_satisfied=i in successes, expert_steps=2)
                for i in range(n)]
    return build_results(episodes, policy=label, env="sim", label=label)


@pytest.fixture
def runs():
    # stage2 solves 0..19; direct_stage2 solves 0..9 and 20..21 (10 won, 2 lost: p = 0.039);
    # stage3 solves 0..18 and 30 (1 won, 1 lost); stage1 solves 0..3; base none; blank solves 0..17
    return {
        "base": _row(set(), "Base (zero-shot)"),
        "direct_stage2": _row(set(range(10)) | {20, 21}, "Direct Stage 2"),
        "stage1": _row(set(range(4)), "SVLL-Stage 1"),
        "stage2": _row(set(range(20)), "SVLL-Stage 2"),
        "stage3": _row(set(range(19)) | {30}, "SVLL-Stage 3"),
        "random": _row(set(), "Random"),
        "stage2_blank": _row(set(range(18)), "SVLL-Stage 2, images blanked"),
    }


def test_key_comparisons_are_judged_on_the_pairs(runs):
    comps = {(c["a"], c["b"]): c for c in paired_comparisons(runs)}
    assert list(comps) == [("stage2", "direct_stage2"), ("stage3", "stage2"), ("stage2", "stage1"),
                           ("stage2", "stage2_blank"), ("stage2", "base")]
    c = comps[("stage2", "direct_stage2")]
    assert (c["n"], c["SR"]["wins"], c["SR"]["losses"]) == (N, 10, 2)
    assert c["SR"]["p"] == pytest.approx(2 * (1 + 12 + 66) / 2**12)
    assert c["SR"]["diff"] == pytest.approx(8 / N) and c["label_b"] == "Direct Stage 2"
    assert c["SPL"]["diff"] == pytest.approx(0.5 * 8 / N)  # every success scores l/p = 2/4
    text = "\n".join(findings(runs))
    assert "Stage 2 after Stage 1 beats Direct Stage 2 (no Stage 1, equal steps): SR 50.0% vs 30.0% on the same 40 tasks " \
           "(10 won, 2 lost; McNemar p = 0.039)" in text
    # one task each way: no verdict, whatever the intervals would say
    assert "Stage 3 (LoRA + Bias-DPO) does not clearly beat Stage 2 in this setting" in text
    assert "within chance" in text
    # two tasks lost to blanking and none won: p = 0.5, not a clear drop
    assert "2 tasks lost to the blanking, 0 won; McNemar p = 0.5): no clear drop" in text
    assert "the model learned far more than chance." in text  # stage2 vs random: 20 won, 0 lost


def test_the_stages_ordering_says_which_rows_are_significantly_above_which(runs):
    order = stage_ordering(runs)
    assert order["rows"] == ["stage2", "stage3", "direct_stage2", "stage1", "base"]
    assert order["tests"] == 10
    above = {(p["a"], p["b"]) for p in order["above"]}
    assert ("stage2", "direct_stage2") in above and ("stage2", "base") in above
    assert ("stage2", "stage3") not in above
    assert ("stage1", "base") not in above  # 4 won, 0 lost: p = 2 / 2^4 = 0.125
    sentence = findings(runs)[-1]
    assert sentence.startswith("The stages by SR: SVLL-Stage 2 50.0% = SVLL-Stage 3 50.0% > Direct Stage 2 30.0%")
    assert "SVLL-Stage 2 above Direct Stage 2, SVLL-Stage 1 and Base (zero-shot)" in sentence


def test_rows_on_other_tasks_fall_back_to_the_intervals():
    runs = {"stage2": _row(set(range(20)), "SVLL-Stage 2"), "stage1": _row(set(range(4)), "SVLL-Stage 1")}
    for e in runs["stage1"]["episodes"]:
        e["task_id"] = "other-" + e["task_id"]
    assert paired_comparisons(runs) == [] and stage_ordering(runs)["above"] == []
    assert any("Stage 2 beats Stage 1 alone: SR 50.0% [" in line for line in findings(runs))


def test_bias_dpo_is_judged_against_plain_dpo_on_the_pairs(runs):
    runs = {**runs, "stage3_dpo": _row(set(range(5)), "SVLL-Stage 3, plain DPO")}
    comps = {(c["a"], c["b"]): c for c in paired_comparisons(runs)}
    assert ("stage3", "stage3_dpo") in comps and ("stage3_dpo", "stage2") in comps
    c = comps[("stage3", "stage3_dpo")]
    assert (c["SR"]["wins"], c["SR"]["losses"]) == (15, 0)  # stage3 solves 0..18 and 30, plain DPO 0..4
    assert c["CVR"]["diff"] == 0 and c["CVR"]["test"] == "paired-cluster-bootstrap"
    text = "\n".join(findings(runs))
    assert "Stage 3 with Bias-DPO beats Stage 3 with plain DPO: SR 50.0% vs 12.5% on the same 40 tasks" in text
