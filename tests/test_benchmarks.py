"""The vision-necessity benchmark end to end at a toy size: it trains both arms, scores them closed-loop
and teacher-forced, and prints the ratio line the README quotes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

import vision_necessity  # noqa: E402


def test_accuracy_by_kind_groups_steps_by_where_the_agent_is():
    from svll.data.records import Step

    def step(history, n_images, decidable):
        return Step(episode_id="e", step=len(history), task="find the Mug", images=["a.png"] * n_images,
                    history=history, action="Observe()", meta={"decidable_from_frame": decidable})

    steps = [step([], 1, True), step(["Observe()"], 3, True), step(["Navigate(Sofa)"], 1, False),
             step(["Navigate(Sofa)", "Open(Sofa)"], 1, True)]
    assert [vision_necessity.step_kind(s) for s in steps] == ["entrance", "room", "close-up", "close-up"]
    acc = vision_necessity.accuracy_by_kind(steps, ["Observe()", None, "Observe()", "Pick(Mug)"], ["Observe()"] * 4)
    assert acc["all"] == {"accuracy": 0.5, "n": 4}
    assert acc["decidable"] == {"accuracy": 1 / 3, "n": 3}
    assert acc["entrance"]["accuracy"] == 1.0 and acc["room"]["accuracy"] == 0.0
    assert acc["close-up"] == {"accuracy": 0.5, "n": 2}


def test_vision_necessity_runs_both_arms(tmp_path):
    out = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "vision_necessity.py"), "--out", str(tmp_path),
         "--eval-episodes", "4", "--val-episodes", "2", "data.train_episodes=6",
         "direct_stage2.overrides.train.max_steps=3", "direct_stage2.overrides.train.logging_steps=1"],
        capture_output=True, text=True, timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert "ratio_blank_over_real=" in out.stdout
    for arm in ("real", "blank"):
        metrics = json.loads((tmp_path / f"{arm}_results.json").read_text())
        assert metrics["SR"]["n"] == 4
        acc = metrics["val_next_action_accuracy"]
        assert acc["all"]["n"] == acc["entrance"]["n"] + acc["room"]["n"] + acc["close-up"]["n"]
        assert acc["entrance"]["n"] == 2


def test_pooled_ratio_sums_the_runs_and_brackets_the_ratio():
    p = vision_necessity.pooled_ratio([(42, 300), (51, 300), (40, 300)], [(22, 300), (23, 300), (29, 300)])
    assert (p["n_real"], p["n_blank"]) == (900, 900)
    assert abs(p["ratio"] - 74 / 133) < 1e-12
    assert p["ci_low"] < p["ratio"] < p["ci_high"]
    # Katz: exp(log(ratio) ± 1.96 * sqrt(1/74 - 1/900 + 1/133 - 1/900)).
    half = 1.96 * (1 / 74 - 1 / 900 + 1 / 133 - 1 / 900) ** 0.5
    assert abs(p["ci_high"] / p["ratio"] - 2.718281828459045 ** half) < 1e-9
    # More episodes at the same rates: a narrower interval.
    q = vision_necessity.pooled_ratio([(420, 3000)], [(220, 3000)])
    assert q["ci_high"] - q["ci_low"] < p["ci_high"] - p["ci_low"]
    # A zero count still gives a finite interval; no real success has no ratio.
    z = vision_necessity.pooled_ratio([(10, 100)], [(0, 100)])
    assert z["ratio"] == 0.0 and 0 < z["ci_high"] < 1
    with pytest.raises(ValueError, match="never succeeded"):
        vision_necessity.pooled_ratio([(0, 100)], [(3, 100)])


def test_pool_reads_results_and_names_what_is_missing(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "real_results.json").write_text(json.dumps({"SR": {"value": 0.2, "n": 50}}))
    (b / "blank_results.json").write_text(json.dumps({"metrics": {"SR": {"value": 0.1, "n": 50}}}))
    vision_necessity.print_pooled([str(a), str(b)])
    assert "ratio_blank_over_real=0.500" in capsys.readouterr().out
    with pytest.raises(ValueError, match="no blank_results.json"):
        vision_necessity.print_pooled([str(a)])
    (b / "blank_results.json").write_text(json.dumps({"SR": {"n": 50}}))
    with pytest.raises(ValueError, match=r"blank_results.json: no SR metric"):
        vision_necessity.print_pooled([str(a), str(b)])
