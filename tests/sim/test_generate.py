"""``svll sim generate`` / ``svll sim show``: the data round-trips through ``svll data convert``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from svll.data.embodied_reasoner import read_embodied_reasoner
from svll.data.records import read_steps
from svll.envs.sim import read_sim_tasks
from svll.errors import DataError, SvllError
from svll.sim.episode import make_instance, run_expert
from svll.sim.generate import category_for_seed, generate_dataset
from svll.sim.render import encode_png, render_views
from svll.sim.splits import SPLIT_SIZE, split_seeds

REPO = Path(__file__).resolve().parents[2]


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "svll.cli", *args], capture_output=True, text=True, cwd=REPO)


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "data"
    res = _cli("sim", "generate", "--episodes", "12", "--seed", "0", "--out", str(out), "--perturb-rate", "0.3")
    assert res.returncode == 0, res.stderr
    assert "12 train episodes" in res.stdout
    return out


def test_round_trip_through_data_convert(generated: Path) -> None:
    steps_file = generated / "steps.jsonl"
    res = _cli("data", "convert", "--format", "embodied-reasoner", str(generated / "train.json"), "--out", str(steps_file))
    assert res.returncode == 0, res.stderr
    steps = read_steps(steps_file)
    by_episode: dict[str, list] = {}
    for s in steps:
        by_episode.setdefault(s.episode_id, []).append(s)
    assert len(by_episode) == 12
    for task_id, ep_steps in by_episode.items():
        seed, category = task_id.split("-")
        episode = run_expert(make_instance(int(seed), category), perturb_rate=0.3)
        assert [s.action for s in ep_steps] == episode.actions
        for t, (step, expert) in enumerate(zip(ep_steps, episode.steps)):
            assert step.history == episode.actions[:t]
            assert len(step.images) == len(expert.views) == (3 if t and episode.actions[t - 1] == "Observe()" else 1)
            frames = [encode_png(img) for img in render_views(expert.views)]
            assert [Path(p).read_bytes() for p in step.images] == frames
            assert step.meta["decidable_from_frame"] == expert.decision.decidable_from_frame
            assert step.meta["category"] == category
            assert step.thought and "<" not in step.thought
    from svll.data.filters import apply_filter

    kept = apply_filter("spatial", steps)  # Stage 1's filter uses the expert's flag
    assert kept.n_kept == sum(s.meta["decidable_from_frame"] for s in steps) and 0 < kept.n_kept < len(steps)


def test_tasks_jsonl_matches_the_episodes(generated: Path) -> None:
    tasks = read_sim_tasks(generated / "tasks.jsonl")
    records = json.loads((generated / "train.json").read_text())
    assert [t.seed for t in tasks] == list(range(12))
    assert [t.category for t in tasks] == [category_for_seed(s) for s in range(12)]
    for task, rec in zip(tasks, records):
        assert rec["id"] == task.task_id
        assert task.expert_length == len(rec["step_meta"]) == len(task.spec["expert_actions"])
        assert task.spec["split"] == "train" and task.spec["perturb_rate"] == 0.3
        assert f'Task: "{task.instruction}"' in rec["messages"][1]["content"]
    manifest = json.loads((generated / "manifest.json").read_text())
    assert manifest["n_episodes"] == 12 and manifest["seeds"] == [0, 11]


def test_same_command_same_bytes(tmp_path: Path) -> None:
    a = generate_dataset(tmp_path / "a", episodes=4, seed=7, progress=False)
    b = generate_dataset(tmp_path / "b", episodes=4, seed=7, progress=False)
    assert a.n_images == b.n_images > 0
    for name in ("train.json", "tasks.jsonl"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a" / "images").rglob("*.png"))
    assert files and all((tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes() for f in files)


def test_rerun_replaces_the_previous_images_only_after_the_new_data_is_in_place(tmp_path: Path) -> None:
    out = tmp_path / "d"
    generate_dataset(out, episodes=2, seed=0, progress=False)
    first = {p.name for p in (out / "images").iterdir()}
    generate_dataset(out, episodes=2, seed=0, image_size=64, progress=False)
    second = {p.name for p in (out / "images").iterdir()}
    assert len(first) == len(second) == 1 and first != second
    res = read_embodied_reasoner(out / "train.json")  # every image it names exists
    assert res.steps and not list(out.glob(".*.tmp"))


def test_splits_never_share_seeds(tmp_path: Path) -> None:
    train, val, test = split_seeds("train", 0, SPLIT_SIZE), split_seeds("val", 0, 10), split_seeds("test", 5, 3)
    assert train[-1] < val[0] and val[-1] < test[0] and list(test) == [2 * SPLIT_SIZE + 5, 2 * SPLIT_SIZE + 6, 2 * SPLIT_SIZE + 7]
    with pytest.raises(SvllError, match="do not fit"):
        split_seeds("train", SPLIT_SIZE - 5, 10)
    with pytest.raises(SvllError):
        split_seeds("eval", 0, 1)
    report = generate_dataset(tmp_path / "t", episodes=3, split="test", tasks_only=True, progress=False)
    tasks = read_sim_tasks(tmp_path / "t" / "tasks.jsonl")
    assert report.seeds == (2 * SPLIT_SIZE, 2 * SPLIT_SIZE + 2) and all(t.seed in split_seeds("test", 0, SPLIT_SIZE) for t in tasks)
    assert not (tmp_path / "t" / "train.json").exists()


def test_cli_errors_are_one_line(tmp_path: Path) -> None:
    res = _cli("sim", "generate", "--episodes", "3", "--seed", str(SPLIT_SIZE - 1), "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and "do not fit" in res.stderr and "Traceback" not in res.stderr
    res = _cli("sim", "generate", "--episodes", "1", "--out", str(tmp_path / "x"), "--perturb-rate", "2")
    assert res.returncode == 2 and "--perturb-rate" in res.stderr
    res = _cli("sim", "generate", "--episodes", "1", "--out", str(tmp_path / "x"), "--image-size", "big")
    assert res.returncode == 2 and "--image-size" in res.stderr


def test_show_writes_a_contact_sheet(tmp_path: Path) -> None:
    from PIL import Image

    out = tmp_path / "sheet.png"
    res = _cli("sim", "show", "--seed", "3", "--category", "composite", "--out", str(out))
    assert res.returncode == 0, res.stderr
    img = Image.open(out)
    assert img.width >= 6 * 224 and img.height > 224


def test_reader_passes_step_meta_into_meta_and_checks_it(tmp_path: Path) -> None:
    from PIL import Image

    Image.new("RGB", (8, 8)).save(tmp_path / "a.png")
    record = {
        "messages": [
            {"role": "user", "content": '<image>Task: "Find the Mug."'},
            {"role": "assistant", "content": "<DecisionMaking>pickup Mug</DecisionMaking>"},
            {"role": "user", "content": "<|feedback|>illegal"},
            {"role": "assistant", "content": "<DecisionMaking>navigate to CounterTop</DecisionMaking>"},
            {"role": "user", "content": "<image>next"},
            {"role": "assistant", "content": "<DecisionMaking>end</DecisionMaking>"},
        ],
        "images": ["a.png", "a.png"],
        "step_meta": [{"decidable_from_frame": True, "category": "search"}, {"decidable_from_frame": False, "source": "x"}],
    }
    path = tmp_path / "train.json"
    path.write_text(json.dumps([record]))
    steps = read_embodied_reasoner(path).steps
    assert [s.meta["decidable_from_frame"] for s in steps] == [True, False]  # the failed turn has no entry
    assert steps[0].meta["category"] == "search" and steps[1].meta["source"] == "embodied-reasoner"
    for bad, field in [({"step_meta": [{}]}, "step_meta"), ({"step_meta": {}}, "step_meta"),
                       ({"step_meta": [{}, 3]}, "step_meta[1]")]:
        path.write_text(json.dumps([{**record, **bad}]))
        with pytest.raises(DataError) as err:
            read_embodied_reasoner(path)
        assert err.value.field == field and err.value.record == 0


def test_stage1_then_stage2_train_on_generated_data(generated: Path, tiny_model_dir: Path, tmp_path: Path) -> None:
    from svll.config import load_config
    from svll.trainers.sft import run_sft

    common = [f"data.train_file={generated / 'train.json'}", "train.max_steps=2", "train.batch_size=4",
              "data.eval_fraction=0", "train.logging_steps=1"]
    s1 = run_sft(load_config(REPO / "configs/tiny/stage1.yaml", [f"model.name_or_path={tiny_model_dir}",
                                                                 f"output_dir={tmp_path / 's1'}", *common]),
                 progress=False)
    data = s1.report["data"]
    # Stage 1 keeps the steps the expert marked decidable from the frame, not a verb list.
    steps = read_embodied_reasoner(generated / "train.json").steps
    assert data["train_steps"] == sum(s.meta["decidable_from_frame"] for s in steps) < len(steps)
    s2 = run_sft(load_config(REPO / "configs/tiny/stage2.yaml", [f"model.name_or_path={tmp_path / 's1'}",
                                                                 f"output_dir={tmp_path / 's2'}", *common]),
                 progress=False)
    assert s2.report["data"]["train_steps"] == len(steps)
    assert all(e["loss"] == e["loss"] for e in s1.report["losses"] + s2.report["losses"])  # finite, logged


def test_recovery_demonstrations_keep_mistakes_in_history_but_never_as_targets(tmp_path: Path) -> None:
    from svll.data.filters import apply_filter

    out = tmp_path / "rec"
    res = _cli("sim", "generate", "--episodes", "16", "--out", str(out), "--mistake-rate", "0.3", "--no-progress")
    assert res.returncode == 0, res.stderr
    assert "deliberate mistakes, never targets" in res.stdout
    loaded = read_embodied_reasoner(out / "train.json")
    steps = loaded.steps
    assert loaded.n_failed_actions == 0  # a rejected mistake is not a <|feedback|> turn: it stays in history
    mistakes = [s for s in steps if s.meta.get("mistake")]
    assert mistakes and any(s.meta["executed"] is False for s in mistakes)
    by_episode: dict[str, list] = {}
    for s in steps:
        by_episode.setdefault(s.episode_id, []).append(s)
    for ep in by_episode.values():
        for prev, nxt in zip(ep, ep[1:]):
            assert nxt.history == [*prev.history, prev.action]  # mistakes included
        # the rejected ones are listed in every later step's history_failed, for prompt.mark_failed
        for t, step in enumerate(ep):
            assert step.meta.get("history_failed", []) == [j for j in range(t) if ep[j].meta.get("executed") is False]
    assert any(s.meta.get("history_failed") for s in steps)
    for name in ("spatial", "temporal"):
        result = apply_filter(name, steps)
        assert not any(s.meta.get("mistake") for s in result.kept)
        assert result.n_dropped >= len(mistakes)
    assert apply_filter("temporal", steps).n_kept == len(steps) - len(mistakes)
    # the task list is the clean expert's: evaluation's SPL reference does not count mistakes
    clean_dir = tmp_path / "clean"
    assert _cli("sim", "generate", "--episodes", "16", "--out", str(clean_dir), "--no-progress").returncode == 0
    assert (out / "tasks.jsonl").read_text() == (clean_dir / "tasks.jsonl").read_text()
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["mistake_rate"] == 0.3 and manifest["n_mistakes"] == len(mistakes)
    res = _cli("sim", "generate", "--episodes", "2", "--out", str(tmp_path / "x"), "--mistake-rate", "2")
    assert res.returncode != 0 and "--mistake-rate" in res.stderr


def test_recovery_demonstrations_under_executed_history_answer_rejected_mistakes_with_feedback(tmp_path: Path) -> None:
    # The same episodes as with the default: executed mistakes stay steps (in later history, never
    # targets); rejected ones become <|feedback|> turns, so they are in no step and no history.
    args = ["sim", "generate", "--episodes", "16", "--mistake-rate", "0.3", "--no-progress"]
    assert _cli(*args, "--out", str(tmp_path / "a")).returncode == 0
    res = _cli(*args, "--out", str(tmp_path / "e"), "--mistake-history", "executed")
    assert res.returncode == 0, res.stderr
    attempted = read_embodied_reasoner(tmp_path / "a" / "train.json")
    executed = read_embodied_reasoner(tmp_path / "e" / "train.json")
    rejected = [s for s in attempted.steps if s.meta.get("mistake") and s.meta["executed"] is False]
    assert rejected, "no rejected mistake: the test would be vacuous"
    assert executed.n_failed_actions == len(rejected)
    assert len(executed.steps) == len(attempted.steps) - len(rejected)
    assert not any(s.meta.get("mistake") and s.meta["executed"] is False for s in executed.steps)
    assert any(s.meta.get("mistake") for s in executed.steps)  # the executed mistakes are still there
    # Each episode's history is its attempted history without the rejected mistakes.
    dropped = {(s.episode_id, s.step) for s in rejected}
    for ep in {s.episode_id for s in attempted.steps}:
        a = [s for s in attempted.steps if s.episode_id == ep]
        e = [s for s in executed.steps if s.episode_id == ep]
        kept = [s for s in a if (s.episode_id, s.step) not in dropped]
        assert [s.action for s in e] == [s.action for s in kept]
        for sa, se in zip(kept, e, strict=True):
            gone = [x.action for x in a[: sa.step] if (x.episode_id, x.step) in dropped]
            want = list(sa.history)
            for g in gone:
                want.remove(g)
            assert se.history == want
            assert [Path(i).read_bytes() for i in se.images] == [Path(i).read_bytes() for i in sa.images]
    manifest = json.loads((tmp_path / "e" / "manifest.json").read_text())
    assert manifest["mistake_history"] == "executed"
    # The counts are the reader's: rejected mistakes are feedback turns, not steps.
    assert manifest["n_steps"] == len(executed.steps)
    assert manifest["n_feedback"] == len(rejected)
    assert manifest["n_mistakes"] == sum(bool(s.meta.get("mistake")) for s in executed.steps)
    assert f"{len(rejected)} rejected mistakes as <|feedback|> turns" in res.stdout
    plain = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert plain["n_steps"] == len(attempted.steps) and "n_feedback" not in plain
    assert _cli(*args, "--out", str(tmp_path / "x"), "--mistake-history", "all").returncode != 0
