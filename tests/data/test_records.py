"""Tests of svll.data.records: Step/PreferencePair dicts and JSONL files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from svll.data.records import (
    PreferencePair,
    Step,
    history_failed,
    read_pairs,
    read_steps,
    write_pairs,
    write_steps,
)
from svll.errors import DataError


def _step(tmp: Path, i: int = 0) -> Step:
    return Step(
        episode_id="ep1",
        step=i,
        task="Put the Apple in the Fridge.",
        images=[str(tmp / "imgs" / f"f{i}.png")],
        history=["Navigate(CounterTop)"] * i,
        action="Pick(Apple)",
        thought="I see the Apple." if i else None,
        meta={"source": "test", "decidable_from_frame": True},
    )


def test_steps_jsonl_round_trip_with_relative_images(tmp_path: Path) -> None:
    steps = [_step(tmp_path, i) for i in range(3)]
    out = tmp_path / "data" / "steps.jsonl"
    write_steps(steps, out)
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["images"] for r in rows] == [[f"../imgs/f{i}.png"] for i in range(3)]
    assert read_steps(out) == steps
    # Moving the folder with its images keeps the paths valid.
    moved = tmp_path / "moved"
    (moved / "data").mkdir(parents=True)
    (moved / "data" / "steps.jsonl").write_text(out.read_text())
    back = read_steps(moved / "data" / "steps.jsonl")
    assert back[0].images == [str((moved / "imgs" / "f0.png").resolve())]
    assert Path(back[0].images[0]).is_absolute()


def test_write_is_atomic_and_leaves_no_temp_file(tmp_path: Path) -> None:
    out = tmp_path / "steps.jsonl"
    write_steps([_step(tmp_path)], out)

    def broken():
        yield _step(tmp_path)
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        write_steps(broken(), out)  # type: ignore[arg-type]
    assert len(read_steps(out)) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["steps.jsonl"]


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ({"step": "0"}, "step"),
        ({"step": True}, "step"),
        ({"episode_id": 3}, "episode_id"),
        ({"images": "a.png"}, "images"),
        ({"images": []}, "images"),
        ({"images": ["a.png", 3]}, "images[1]"),
        ({"history": [None]}, "history[0]"),
        ({"thought": 1}, "thought"),
        ({"meta": []}, "meta"),
        ({"meta": {"history_failed": 0}}, "meta.history_failed"),
        ({"meta": {"history_failed": ["0"]}}, "meta.history_failed[0]"),
        ({"history": ["Observe()"] * 3, "meta": {"history_failed": [3]}}, "meta.history_failed"),
        ({"history": ["Observe()"] * 3, "meta": {"history_failed": [1, 1]}}, "meta.history_failed"),
        ({"history": ["Observe()"] * 3, "meta": {"history_failed": [-1]}}, "meta.history_failed"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_from_dict_names_the_field(tmp_path: Path, patch: dict, field: str) -> None:
    d = _step(tmp_path).to_dict() | patch
    with pytest.raises(DataError) as ei:
        Step.from_dict(d)
    assert ei.value.field == field


def test_history_failed_round_trips_and_defaults_to_none(tmp_path: Path) -> None:
    step = _step(tmp_path, 3)
    assert history_failed(step) == []
    step.meta["history_failed"] = [0, 2]
    out = tmp_path / "s.jsonl"
    write_steps([step], out)
    (back,) = read_steps(out)
    assert history_failed(back) == [0, 2] and back == step


def test_from_dict_missing_field(tmp_path: Path) -> None:
    d = _step(tmp_path).to_dict()
    del d["action"]
    with pytest.raises(DataError) as ei:
        Step.from_dict(d)
    assert ei.value.field == "action"


def test_read_steps_reports_line_and_field(tmp_path: Path) -> None:
    good = json.dumps(_step(tmp_path).to_dict())
    bad = json.dumps(_step(tmp_path).to_dict() | {"task": None})
    path = tmp_path / "s.jsonl"
    path.write_text("\n".join([good, good, bad]) + "\n")
    with pytest.raises(DataError) as ei:
        read_steps(path)
    assert (ei.value.file, ei.value.record, ei.value.field) == (str(path), 2, "task")
    path.write_text(good + "\n{not json\n")
    with pytest.raises(DataError, match="malformed JSON") as ei:
        read_steps(path)
    assert ei.value.record == 1
    with pytest.raises(DataError, match="not found"):
        read_steps(tmp_path / "missing.jsonl")


def test_preference_pairs_round_trip(tmp_path: Path) -> None:
    prompt = _step(tmp_path, 1)
    prompt.action = ""
    pair = PreferencePair(prompt, "Pick(Apple)", "Navigate(Fridge)", "invalid_navigation", "rollout", -1.5)
    d = pair.to_dict()
    assert "action" not in d["prompt"]
    assert PreferencePair.from_dict(d) == pair
    out = tmp_path / "p" / "pairs.jsonl"
    write_pairs([pair, pair], out)
    assert json.loads(out.read_text().splitlines()[0])["prompt"]["images"] == ["../imgs/f1.png"]
    assert read_pairs(out) == [pair, pair]


@pytest.mark.parametrize(
    ("patch", "field"),
    [
        ({"source": "magic"}, "source"),
        ({"chosen": ""}, "chosen"),
        ({"policy_logp": "x"}, "policy_logp"),
        ({"prompt": {"task": "t"}}, "prompt.episode_id"),
        ({"extra": 1}, "extra"),
    ],
)
def test_pair_from_dict_names_the_field(tmp_path: Path, patch: dict, field: str) -> None:
    prompt = _step(tmp_path)
    prompt.action = ""
    d = PreferencePair(prompt, "Pick(Apple)", "Navigate(Fridge)", "synthetic:x", "counterfactual").to_dict()
    with pytest.raises(DataError) as ei:
        PreferencePair.from_dict(d | patch)
    assert ei.value.field == field
