import json
import subprocess
import sys
from pathlib import Path

from conftest import ER_SAMPLE

REPO = Path(__file__).resolve().parents[1]


def _run(*args, cwd=REPO):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=cwd)


def test_train_help_lists_the_three_stages():
    out = _run("-m", "svll.train", "--help")
    assert out.returncode == 0
    for stage in ("stage1", "stage2", "stage3"):
        assert stage in out.stdout
    out = _run("-m", "svll.cli", "train", "--help")
    assert out.returncode == 0 and "stage3" in out.stdout


def test_config_typo_is_one_line_and_status_2(tmp_path):
    out = _run("-m", "svll.train", "stage1", "--config", "configs/tiny/stage1.yaml", "train.lerning_rate=1")
    assert out.returncode == 2
    assert "train.lerning_rate" in out.stderr and "Traceback" not in out.stderr


def test_missing_model_path_is_one_line(tmp_path):
    out = _run("-m", "svll.train", "stage1", "--config", "configs/tiny/stage1.yaml",
               f"model.name_or_path={tmp_path}/absent/model", f"output_dir={tmp_path}/o")
    assert out.returncode == 2, out.stderr
    assert "does not exist" in out.stderr and "Traceback" not in out.stderr


def test_data_convert_writes_steps(tmp_path):
    out_file = tmp_path / "steps.jsonl"
    out = _run("-m", "svll.cli", "data", "convert", "--format", "embodied-reasoner", str(ER_SAMPLE), "--out", str(out_file))
    assert out.returncode == 0, out.stderr
    rows = [json.loads(line) for line in out_file.read_text().splitlines()]
    assert rows and set(rows[0]) >= {"episode_id", "step", "task", "images", "history", "action", "thought", "meta"}
    assert not Path(rows[0]["images"][0]).is_absolute()
    assert (out_file.parent / rows[0]["images"][0]).is_file()


def test_bad_record_is_named_and_skip_counts_it(tmp_path):
    records = json.loads(ER_SAMPLE.read_text())[:3]
    records[1]["images"] = records[1]["images"][:-1]  # one <image> without its file
    bad = ER_SAMPLE.parent / "_bad_tmp.json"
    try:
        bad.write_text(json.dumps(records))
        out = _run("-m", "svll.cli", "data", "convert", "--format", "embodied-reasoner", str(bad), "--out",
                   str(tmp_path / "s.jsonl"))
        assert out.returncode == 2 and "record 1" in out.stderr, out.stderr
        out = _run("-m", "svll.cli", "data", "convert", "--format", "embodied-reasoner", str(bad), "--out",
                   str(tmp_path / "s.jsonl"), "--on-error", "skip")
        assert out.returncode == 0 and "1 records skipped" in out.stdout
    finally:
        bad.unlink()


def test_tiny_then_stage1_then_stage2_from_the_command_line(tmp_path):
    base = tmp_path / "base"
    out = _run("-m", "svll.cli", "model", "tiny", "--out", str(base), "--size", "xs", "--seed", "3")
    assert out.returncode == 0, out.stderr
    common = ["train.max_steps=2", "train.batch_size=2", "data.max_samples=4", "data.eval_fraction=0", "--no-progress"]
    out = _run("-m", "svll.train", "stage1", "--config", "configs/tiny/stage1.yaml",
               f"model.name_or_path={base}", f"output_dir={tmp_path}/s1", *common)
    assert out.returncode == 0, out.stderr
    out = _run("-m", "svll.cli", "train", "stage2", "--config", "configs/tiny/stage2.yaml",
               f"model.name_or_path={tmp_path}/s1", f"output_dir={tmp_path}/s2", *common)
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "s2" / "model.safetensors").is_file() and (tmp_path / "s2" / "svll_config.yaml").is_file()
    # Stage 3 from the Stage 2 output, then the merged export loads with plain transformers.
    out = _run("-m", "svll.train", "stage3", "--config", "configs/tiny/stage3.yaml",
               f"model.name_or_path={tmp_path}/s2", f"output_dir={tmp_path}/s3", "train.max_steps=1",
               "train.batch_size=2", "data.max_samples=4", "--no-progress")
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "s3" / "adapter_model.safetensors").is_file()
    assert (tmp_path / "s3" / "svll_config.yaml").is_file()
    out = _run("-m", "svll.cli", "export", "--merge-lora", str(tmp_path / "s3"), "--out", str(tmp_path / "merged"))
    assert out.returncode == 0, out.stderr
    code = ("import sys, transformers; m = transformers.Qwen2_5_VLForConditionalGeneration.from_pretrained(sys.argv[1]);"
            " print(type(m).__name__, any('lora' in n for n, _ in m.named_parameters()))")
    out = _run("-c", code, str(tmp_path / "merged"))
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["Qwen2_5_VLForConditionalGeneration", "False"]


def test_export_of_a_missing_adapter_is_one_line(tmp_path):
    out = _run("-m", "svll.cli", "export", "--merge-lora", str(tmp_path / "nope"), "--out", str(tmp_path / "m"))
    assert out.returncode == 2
    assert "Traceback" not in out.stderr and str(tmp_path / "nope") in out.stderr


def test_stage3_without_pairs_file_is_one_line(tmp_path):
    out = _run("-m", "svll.train", "stage3", "--config", "configs/tiny/stage3.yaml",
               f"data.train_file={tmp_path}/absent.jsonl", f"model.name_or_path={tmp_path}", f"output_dir={tmp_path}/o")
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
