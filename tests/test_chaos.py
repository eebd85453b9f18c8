"""Chaos: the tiny pipeline killed with SIGKILL at 23 seeded random moments and restarted each time ends
with the run directory of an uninterrupted run (slow).

The moments are spread over every step: kill ``i`` waits for its step to start (its ``running`` or
``resuming`` line) and then a random part of that step's uninterrupted duration, so it lands inside
data generation, training (before, during and after a checkpoint), the preference rollouts, the
evaluations and the report writing. After the last kill the pipeline runs to its end. Then the
results JSONs and the report's tables must equal the uninterrupted run's (less timings, dates and the
run directory's own path), and nothing may be partial: no ``*.tmp``, no JSONL line that does not
parse, no checkpoint without its trainer state or a shard, no lock left.
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
CONFIG = "configs/tiny/pipeline.yaml"
CHECKPOINTS = ["stage1.overrides.train.save_steps=10", "stage2.overrides.train.save_steps=10",
               "direct_stage2.overrides.train.save_steps=10", "stage3.overrides.train.save_steps=2"]
# (stage3.overrides reach the plain-DPO Stage 3 too: it is Stage 3's config with the loss at standard DPO)
"""A checkpoint halfway through each training stage (the tiny config saves only at the end), so a kill
can land before, during and after one and the restart resumes from it."""
KILLS = 23
SEED = 0
TIMING_KEYS = {"created", "seconds"}
"""Fields that only say when or how fast (the results' ``created``, ``config.seconds``)."""

pytestmark = pytest.mark.slow


def _command(run: Path) -> list[str]:
    return [sys.executable, "-m", "svll.cli", "pipeline", "--config", CONFIG, f"output_dir={run}", *CHECKPOINTS,
            "--no-progress"]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "SVLL_HELD_LOCKS"}
    return {**env, "PYTHONPATH": str(REPO / "src"), "HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}


_STEP_LINE = re.compile(r"^\[\s*\d+/\d+\] (\S+)\s+(running|resuming|finished)")


def _run_and_kill(run: Path, step: str | None, delay: float, order: list[str] | None = None
                  ) -> tuple[int, bool, list[str]]:
    """Run the pipeline; once ``step`` (or the first step after it in ``order`` that runs) starts, SIGKILL it
    ``delay`` s later, or as it finishes if that comes first. Returns (rc, where it was killed or None, output)."""
    proc = subprocess.Popen(_command(run), cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    killed = threading.Event()
    where = {"at": "start"}

    def kill() -> None:
        if proc.poll() is None:
            killed.set()
            proc.send_signal(signal.SIGKILL)
            where["killed"] = where["at"]

    timer: threading.Timer | None = None
    target = None
    lines = []
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line)
        m = _STEP_LINE.match(line)
        if m:
            where["at"] = f"in {m.group(1)}" if m.group(2) != "finished" else f"after {m.group(1)}"
        if not m or step is None or order is None:
            continue
        if timer is None and m.group(2) != "finished" and order.index(m.group(1)) >= order.index(step):
            target = m.group(1)
            timer = threading.Timer(delay, kill)
            timer.start()
        elif timer is not None and m.group(2) == "finished" and m.group(1) == target and not killed.is_set():
            timer.cancel()  # the step was quicker than this time: kill it as it ends, between its marker and the next
            kill()
    rc = proc.wait(timeout=600)
    if timer is not None:
        timer.cancel()
    return rc, where.get("killed") if killed.is_set() else None, lines


def _normalized(obj: Any, run: Path) -> Any:
    if isinstance(obj, dict):
        return {k: _normalized(v, run) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [_normalized(v, run) for v in obj]
    return obj.replace(str(run), "RUN") if isinstance(obj, str) else obj


def _tables(report: Path, run: Path) -> list[str]:
    rows = [line.replace(str(run), "RUN") for line in report.read_text(encoding="utf-8").splitlines()
            if line.startswith("|")]
    rows = [re.sub(r"\| (\d+m\d\ds|\d+(\.\d+)?s) \|", "| TIME |", r) for r in rows]  # a step's duration
    return [re.sub(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\S*", "DATE", r) for r in rows]  # when it finished


def _partial_files(run: Path) -> list[str]:
    from svll.locks import LOCK_FILENAME
    from svll.trainers.stages import checkpoint_problem

    bad = [f"{p}: temporary file" for p in run.rglob("*.tmp")]
    bad += [f"{p}: lock left" for p in run.rglob(LOCK_FILENAME)]
    for p in run.rglob("*.jsonl"):
        text = p.read_text(encoding="utf-8")
        if text and not text.endswith("\n"):
            bad.append(f"{p}: last line unterminated")
        for i, line in enumerate(text.splitlines()):
            try:
                json.loads(line)
            except ValueError:
                bad.append(f"{p}: line {i} is not JSON")
    for p in run.rglob("*.json"):
        try:
            json.loads(p.read_text(encoding="utf-8"))
        except ValueError:
            bad.append(f"{p}: not JSON")
    for ckpt in run.rglob("checkpoint-*"):
        if ckpt.is_dir() and (why := checkpoint_problem(ckpt)):
            bad.append(f"{ckpt}: {why}")
    return bad


def test_a_kill_in_every_step_all_recovered(tmp_path: Path) -> None:
    t0 = time.perf_counter()
    ref = tmp_path / "ref"
    rc, _, out = _run_and_kill(ref, None, 0.0)
    assert rc == 0, "".join(out[-40:])
    seconds = {p.name.split(".")[0]: float(json.loads(p.read_text())["seconds"])
               for p in (ref / "steps").glob("*.done.json")}
    steps = [m.group(1) for line in out if (m := _STEP_LINE.match(line)) and m.group(2) == "running"]
    assert len(steps) == len(seconds) == 21

    # One kill in every step, the two left over in two training stages; in the pipeline's order.
    rng = random.Random(SEED)
    extra = rng.sample(["stage1", "stage2", "direct_stage2", "stage3", "stage3_dpo"], KILLS - len(steps))
    plan = [(s, rng.uniform(0.0, 0.9 * max(seconds[s], 0.05))) for s in sorted(steps + extra, key=steps.index)]
    run = tmp_path / "run"
    log = []
    for step, delay in plan:
        rc, killed, out = _run_and_kill(run, step, delay, steps)
        log.append(f"{step} +{delay:.2f}s: {f'killed {killed}' if killed else f'exit {rc}'}")
        assert killed or rc == 0, "".join(out[-40:])
        assert not any("Traceback" in line for line in out), "".join(out[-60:])
    rc, _, out = _run_and_kill(run, None, 0.0)
    assert rc == 0 and not any("Traceback" in line for line in out), "".join(out[-60:])
    n_killed = sum(": killed" in entry for entry in log)
    resumed = (run / "pipeline.log").read_text(encoding="utf-8").count("resuming from its checkpoint")
    print(f"\nchaos: {n_killed} of {len(plan)} runs killed, all recovered ({resumed} training stages resumed from a "
          f"checkpoint); {time.perf_counter() - t0:.0f}s in all\n  " + "\n  ".join(log))
    assert n_killed >= KILLS - 1, log  # only the report's kill can come too late, as the process exits

    assert _partial_files(run) == []
    for path in sorted((ref / "eval").glob("*.json")):
        assert _normalized(json.loads((run / "eval" / path.name).read_text()), run) == \
            _normalized(json.loads(path.read_text()), ref), path.name
    assert sorted(p.name for p in (run / "eval").glob("*.json")) == sorted(p.name for p in (ref / "eval").glob("*.json"))
    assert _tables(run / "report.md", run) == _tables(ref / "report.md", ref)
