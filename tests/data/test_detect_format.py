"""svll.data.validate.detect_format, and Stage 3 fed a file that is not preference pairs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from conftest import ASSETS, ER_SAMPLE
from svll.cli import main
from svll.data.validate import detect_format

REPO = Path(__file__).resolve().parents[2]


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def test_detect_format(tmp_path: Path) -> None:
    assert detect_format(ER_SAMPLE) == "embodied-reasoner"
    assert detect_format(ASSETS / "er_test_tasks.json") == "embodied-reasoner-tasks"
    pairs = next((ASSETS / "pref_sample").glob("*.jsonl"))
    assert detect_format(pairs) == "pairs"
    steps = _write(tmp_path / "s.jsonl", json.dumps({"task": "t", "images": [], "history": [], "action": "Observe()"}))
    assert detect_format(steps) == "steps"
    tasks = _write(tmp_path / "tasks.jsonl", json.dumps({"task_id": "1-search", "instruction": "Find it."}))
    assert detect_format(tasks) == "tasks"
    results = _write(tmp_path / "r.json", json.dumps({"schema": "svll.eval.results/1", "label": "x"}, indent=1))
    assert detect_format(results) == "results"
    assert detect_format(REPO / "configs" / "tiny" / "stage3.yaml") == "config"
    one_line_er = _write(tmp_path / "er.jsonl", ER_SAMPLE.read_text(encoding="utf-8").replace("\n", " "))
    assert detect_format(one_line_er) == "embodied-reasoner"
    assert detect_format(_write(tmp_path / "e", "")) is None
    assert detect_format(_write(tmp_path / "n", "[1, 2")) is None
    assert detect_format(tmp_path / "missing") is None


@pytest.mark.parametrize("train_file, looks", [
    (ER_SAMPLE, "an Embodied-Reasoner training file"),
    (ASSETS / "er_test_tasks.json", "an Embodied-Reasoner test-task file"),
])
def test_stage3_says_what_the_file_looks_like(tiny_model_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                              train_file: Path, looks: str) -> None:
    status = main(["train", "stage3", "--config", str(REPO / "configs" / "tiny" / "stage3.yaml"),
                   f"model.name_or_path={tiny_model_dir}", f"data.train_file={train_file}",
                   f"output_dir={tmp_path / 's3'}", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1, err
    assert f"{train_file}: this looks like {looks}" in err[0] and "), not preference pairs" in err[0]
    assert "svll prefs build" in err[0] and "got list" not in err[0]
