"""The demo's Direct Stage 2 recipe on N training episodes, scored on val-split tasks (never the test split).

Trains ``configs/demo.yaml``'s resolved Direct Stage 2 (the same config ``benchmarks/train_throughput.py``
trains: xs tiny model, batch 8, 112 px, the demo's schedule, one torch thread) from a fresh base on ``N``
train-split episodes, holding out 5% of them for next-action accuracy, then evaluates it closed-loop on
the first ``--val-episodes`` val-split tasks. Prints one JSON line; used to tune the demo's data size and
steps (docs/results.md, 2026-12-18). Any ``KEY=VALUE`` is a stage override for the run.

    PYTHONPATH=src python scripts/stage2_val.py --episodes 3000 --steps 10000 --out /tmp/s2val/n3000
    PYTHONPATH=src python scripts/stage2_val.py --episodes 1000 --steps 10000 --out /tmp/s2val/n1000 train.learning_rate=3e-3
    PYTHONPATH=src python scripts/stage2_val.py --episodes 1000 --steps 14000 --mistake-rate 0.1 --out /tmp/s2val/m01
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    from svll.cli.common import tuning_split_type

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=1000, help="train-split episodes (seeds 0..N-1)")
    p.add_argument("--steps", type=int, default=10000, help="optimizer steps")
    p.add_argument("--mistake-rate", type=float, default=0.0,
                   help="recovery demonstrations in the training episodes (data.mistake_rate; 0: none)")
    p.add_argument("--val-episodes", type=int, default=200, help="val-split tasks to evaluate on (seeds 0..)")
    p.add_argument("--split", default="val", type=tuning_split_type("stage2_val.py"),
                   help="the split scored on: val (a tuning tool refuses test)")
    p.add_argument("--out", required=True, type=Path, help="work directory (data, base, model, val results)")
    p.add_argument("overrides", nargs="*", help="stage overrides, e.g. train.learning_rate=3e-3")
    a = p.parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, str(REPO / "benchmarks"))
    from train_throughput import stage2_config

    from svll.modeling import save_tiny_model
    from svll.sim.generate import generate_dataset
    from svll.trainers.sft import run_sft

    a.out.mkdir(parents=True, exist_ok=True)
    data = generate_dataset(a.out / "data", episodes=a.episodes, seed=0, split="train", image_size=112,
                            perturb_rate=0.1, mistake_rate=a.mistake_rate, progress=False)
    val = generate_dataset(a.out / a.split, episodes=a.val_episodes, seed=0, split=a.split, image_size=112,
                           perturb_rate=0.1, progress=False)
    base = Path(save_tiny_model(a.out / "base", size="xs", seed=0))
    run = argparse.Namespace(steps=a.steps, logging_steps=500, overrides=["data.eval_fraction=0.05", *a.overrides])
    cfg = stage2_config(base, a.out / "data" / "train.json", a.out / "model", run, "new")
    start = time.perf_counter()
    report = run_sft(cfg, progress=False).report
    seconds = time.perf_counter() - start
    results = a.out / "val_results.json"
    subprocess.run([sys.executable, "-m", "svll.cli", "eval", "--policy", f"hf:{a.out / 'model'}", "--env", "sim",
                    "--tasks", str(a.out / a.split / "tasks.jsonl"), "--episodes", str(a.val_episodes),
                    "--batch-size", "16", "--out", str(results), "--no-progress"], check=True)
    metrics = json.loads(results.read_text(encoding="utf-8"))["metrics"]
    print(json.dumps({"episodes": a.episodes, "mistake_rate": a.mistake_rate, "train_steps": data.n_steps, "val_tasks": val.n_episodes,
                      "steps": a.steps, "train_seconds": round(seconds, 1), "heldout": report.get("eval"),
                      "val": {k: v.get("value", v) if isinstance(v, dict) else v for k, v in metrics.items()},
                      "overrides": a.overrides}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
