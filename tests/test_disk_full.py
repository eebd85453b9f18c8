"""A full disk (the writer fails with ENOSPC) while writing data, pairs, results and checkpoints: the
previous good file stays, and the error is one line saying what could not be written (exit 2)."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from typing import Any

import pytest

from conftest import ER_SAMPLE
from svll.atomic import atomic_write_json, check_writable
from svll.cli import main
from svll.data.records import PreferencePair, Step, read_pairs, write_pairs
from svll.errors import OutputError

REPO = Path(__file__).resolve().parents[1]


class _FullFile:
    """A file object on a full disk: every write raises ENOSPC, as a real one does once the disk is full."""

    def __init__(self, f: Any) -> None:
        self._f = f

    def write(self, data: Any) -> int:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)

    def __enter__(self) -> _FullFile:
        return self

    def __exit__(self, *exc: Any) -> Any:
        return self._f.__exit__(*exc)


def _fill(monkeypatch: pytest.MonkeyPatch, *folders: Path) -> None:
    """Make every file opened by fd (svll.atomic's writer) under ``folders`` a file on a full disk."""
    real = os.fdopen

    def fdopen(fd: int, *args: Any, **kwargs: Any) -> Any:
        f = real(fd, *args, **kwargs)
        where = os.readlink(f"/proc/self/fd/{fd}")
        return _FullFile(f) if any(where.startswith(str(d)) for d in folders) else f

    monkeypatch.setattr(os, "fdopen", fdopen)


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("svll: error: "), err
    return err[0]


def _no_tmp(folder: Path) -> None:
    assert not [p for p in folder.rglob("*.tmp")], "a temporary file was left behind"


def test_data_sim_generate(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "data"
    assert main(["sim", "generate", "--episodes", "2", "--out", str(out), "--no-progress"]) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()
    _fill(monkeypatch, out)
    assert main(["sim", "generate", "--episodes", "3", "--seed", "5", "--out", str(out), "--no-progress"]) == 2
    line = _one_error_line(capsys)
    assert f"could not write {out}" in line and "No space left on device (ENOSPC)" in line
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before  # train.json, tasks, images
    _no_tmp(out)


def test_data_convert(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "steps.jsonl"
    assert main(["data", "convert", "--format", "embodied-reasoner", str(ER_SAMPLE), "--out", str(out)]) == 0
    before = out.read_bytes()
    capsys.readouterr()
    _fill(monkeypatch, tmp_path)
    assert main(["data", "convert", "--format", "embodied-reasoner", str(ER_SAMPLE), "--out", str(out)]) == 2
    line = _one_error_line(capsys)
    assert f"could not write {out}" in line and "the previous file is unchanged" in line
    assert out.read_bytes() == before
    _no_tmp(tmp_path)


def _pair(task: str, img: Path) -> PreferencePair:
    prompt = Step(episode_id="e", step=0, task=task, images=[str(img)], history=[], action="")
    return PreferencePair(prompt, "Observe()", "Navigate(Sofa)", "invalid_action", "rollout")


def test_pairs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    img = tmp_path / "a.png"
    img.write_bytes(b"")
    path = tmp_path / "prefs" / "pairs.jsonl"
    write_pairs([_pair("old", img)], path)
    _fill(monkeypatch, path.parent)
    with pytest.raises(OutputError, match=f"could not write {path}: No space left on device.*previous file is unchanged"):
        write_pairs([_pair("new", img), _pair("newer", img)], path)
    assert [p.prompt.task for p in read_pairs(path)] == ["old"]
    _no_tmp(tmp_path)


def test_results_are_kept_elsewhere(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval" / "random.json"
    atomic_write_json(out, {"previous": True})
    monkeypatch.chdir(tmp_path)
    _fill(monkeypatch, out.parent)
    assert main(["eval", "--policy", "random", "--episodes", "2", "--out", str(out), "--no-progress"]) == 2
    line = _one_error_line(capsys)
    assert f"could not write {out}: No space left on device" in line
    kept = Path(line.rpartition("the results were kept in ")[2])
    assert kept.is_file() and json.loads(kept.read_text())["n_episodes"] == 2
    kept.unlink()
    assert json.loads(out.read_text()) == {"previous": True}
    _no_tmp(out.parent)


def test_results_nowhere_to_keep(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from svll.eval.results import write_results

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)
    _fill(monkeypatch, tmp_path)
    with pytest.raises(OutputError, match="could not be kept anywhere else either"):
        write_results({"x": 1}, tmp_path / "r.json")
    _no_tmp(tmp_path)


@pytest.mark.slow
def test_checkpoints(tiny_model_dir: Path, tmp_path: Path) -> None:
    """The disk fills while the second checkpoint is saved: the first stays whole, the half-saved one goes."""
    import transformers.modeling_utils as mu

    from svll.config import load_config
    from svll.trainers.stages import checkpoint_problem, run_stage

    out = tmp_path / "stage1"
    cfg = load_config(REPO / "configs" / "tiny" / "stage1.yaml", [
        f"model.name_or_path={tiny_model_dir}", f"output_dir={out}", f"data.train_file={ER_SAMPLE}",
        "data.max_samples=8", "data.eval_fraction=0", "train.max_steps=4", "train.batch_size=4",
        "train.logging_steps=2", "train.save_steps=2"], stage="stage1")
    real, calls = mu.safe_save_file, []

    def save_file(tensors: Any, filename: str, *args: Any, **kwargs: Any) -> None:
        calls.append(filename)
        if len(calls) == 2:
            Path(filename).write_bytes(b"half a shard")
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), filename)
        real(tensors, filename, *args, **kwargs)

    mp = pytest.MonkeyPatch()
    mp.setattr(mu, "safe_save_file", save_file)
    try:
        with pytest.raises(OutputError) as err:
            run_stage(cfg, progress=False)
    finally:
        mp.undo()
    msg = str(err.value)
    assert "\n" not in msg and f"could not write {calls[1]}: No space left on device" in msg
    assert f"the last whole checkpoint, {out / 'checkpoint-2'}, is kept" in msg
    assert checkpoint_problem(out / "checkpoint-2") is None and not (out / "checkpoint-4").exists()


def test_check_writable_refuses_before_the_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="is a directory"):
        check_writable(tmp_path)
    with pytest.raises(OutputError, match="is a file, a directory is expected"):
        check_writable(tmp_path / "f", directory=True)
    with pytest.raises(OutputError, match="cannot create"):
        check_writable(tmp_path / "f" / "x.json")
    # svll eval --out in an unwritable place stops before running an episode.
    # (the argparse type refuses it while parsing; check_writable backs it for library callers)
    with pytest.raises(SystemExit) as exit_info:
        main(["eval", "--policy", "random", "--episodes", "2", "--out", "/proc/x.json", "--no-progress"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "argument --out: cannot write '/proc/x.json'" in err[0], err
