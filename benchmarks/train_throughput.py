"""The demo's Stage 2, trained the old way and the new way for the same steps: steps per second — one process.

    python benchmarks/train_throughput.py                     # 100 episodes, 400 steps, 2 rounds
    python benchmarks/train_throughput.py --episodes 1000 --steps 3500 --rounds 1   # the demo's size
    python benchmarks/train_throughput.py --parallel 2        # two new-way stages at once on the 2 cores
    python benchmarks/train_throughput.py --quick             # a smoke run (tests/test_benchmarks.py)

Both ways run ``svll.trainers.sft.run_sft`` on the Direct Stage 2 config that ``configs/demo.yaml``
resolves to (xs tiny model, batch 8, 112 px frames, history full, short system text, the demo's
learning-rate schedule, one torch thread), from the same saved base model and the same simulator
episodes (train split, seeds 0..N-1, generated here), with the same seed:

- old: ``train.pre_encode=false``, one data-loader worker (``dataloader_workers: 1``) and transformers'
  own vision forwards (``model.fast_path=false``): every batch's steps tokenised and their images decoded
  and processed as the batch is drawn — what the demo did before issue 21.
- encoded: the training steps encoded once before the first step (``train.pre_encode`` on, no worker;
  their mrope positions computed then too), transformers' own vision forwards.
- new: the demo's settings now: encoded, and svll's faster vision forwards (``model.fast_path``, on by
  default: the patch embedding as one matrix product, the vision attention one batched call;
  :mod:`svll.modeling.fastpath`).

``--parallel 2`` runs two new-way stages at once, one process each (Stage 2 beside Direct Stage 2, as
the pipeline's ``jobs:`` schedules them), and sums their steps per second; the old way still runs one
stage at a time with its worker, as the demo did. A run's time is the whole stage as the pipeline runs it (model and data loading, the encoding, the
training loop, saving), so the new way pays for its encoding here. Keep ``steps x 8 / train steps``
(epochs) near the demo's (3,500 x 8 over ~6,800 steps: ~4) for a fair share of encoding; the default
is 400 steps over ~680 (100 episodes). The two ways alternate over ``--rounds`` (swapping who goes
first), so a busy spell of a shared machine falls on both; each way's median is used. Their loss
curves must agree (same batches): old and encoded bit for bit, new to a relative 1e-3 (the fast path's
rounding); the script fails if not. The last lines are ``ratio_encoded=X`` (encoded / old, steps per
second) and ``ratio_steps_per_second=X`` (new / old).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]

WAYS: dict[str, list[str]] = {
    "old": ["train.pre_encode=false", "train.dataloader_workers=1", "model.fast_path=false"],
    "encoded": ["train.pre_encode=true", "train.dataloader_workers=0", "model.fast_path=false"],
    "new": ["train.pre_encode=true", "train.dataloader_workers=0", "model.fast_path=true"],
}
FAST_PATH_LOSS_RTOL = 1e-3
"""The fast path's rounding differs from the stock forwards': its loss curve must agree to this relative
difference; old and encoded (the same forwards) must agree bit for bit."""


def stage2_config(base: Path, train_file: Path, out: Path, a: argparse.Namespace, way: str) -> Any:
    """The demo's Direct Stage 2 config, pointed at this benchmark's model, data and output."""
    from svll.config.overrides import apply_overrides
    from svll.config.stages import Stage2Config
    from svll.pipeline.recipe import load_pipeline_config, resolve_stage_configs

    demo = load_pipeline_config(REPO / "configs" / "demo.yaml", [f"output_dir={out.parent / 'pipeline'}"])
    cfg = resolve_stage_configs(demo)["direct_stage2"].model_dump(mode="json")
    cfg["model"]["name_or_path"] = str(base)
    cfg["data"]["train_file"] = str(train_file)
    cfg["output_dir"] = str(out)
    overrides = [f"train.max_steps={a.steps}", "train.save_steps=1000000", f"train.logging_steps={a.logging_steps}",
                 "data.eval_fraction=0.0", *WAYS[way], *a.overrides]
    return Stage2Config.model_validate(apply_overrides(cfg, overrides))


def run_way(base: Path, train_file: Path, work: Path, a: argparse.Namespace, way: str, r: int) -> dict[str, Any]:
    from svll.trainers.sft import run_sft

    out = work / f"{way}_{r}"
    cfg = stage2_config(base, train_file, out, a, way)
    start = time.perf_counter()
    report = run_sft(cfg, progress=False).report
    seconds = time.perf_counter() - start
    shutil.rmtree(out, ignore_errors=True)
    return {"s": seconds, "steps": report["train"]["global_step"], "losses": [e["loss"] for e in report["losses"]],
            "performance": report.get("performance", {}), "train_steps": report["data"]["train_steps"]}


def _child(queue: Any, args: tuple[Any, ...]) -> None:
    queue.put(run_way(*args))


def run_parallel(base: Path, train_file: Path, work: Path, a: argparse.Namespace, way: str, r: int) -> dict[str, Any]:
    """``a.parallel`` runs of ``way`` at once, one process each (as the pipeline's ``jobs:`` runs Stage 2 and Direct
    Stage 2 side by side); ``s`` is the wall time until the last ends, ``steps`` their sum."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    procs = [ctx.Process(target=_child, args=(queue, (base, train_file, work, a, way, r * 100 + j)))
             for j in range(a.parallel)]
    start = time.perf_counter()
    for p in procs:
        p.start()
    results = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    seconds = time.perf_counter() - start
    if any(p.exitcode for p in procs):
        raise SystemExit(f"a {way} run failed")
    return {"s": seconds, "steps": sum(x["steps"] for x in results), "losses": results[0]["losses"],
            "performance": results[0]["performance"], "train_steps": results[0]["train_steps"],
            "each_s": [x["s"] for x in results]}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=100, help="train-split simulator episodes")
    p.add_argument("--steps", type=int, default=400, help="optimizer steps per run")
    p.add_argument("--rounds", type=int, default=2, help="runs of each way (alternating who goes first)")
    p.add_argument("--logging-steps", type=int, default=50, help="loss log interval (the curves are compared)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (the demo: 1)")
    p.add_argument("--parallel", type=int, default=1,
                   help="new-way runs at once, one process each (2: Stage 2 beside Direct Stage 2 on both cores); "
                        "the old way runs alone, as the demo ran its stages one after the other")
    p.add_argument("--quick", action="store_true", help="a smoke run: 12 episodes, 12 steps, 1 round")
    p.add_argument("--json", help="also write the results here")
    p.add_argument("overrides", nargs="*", help="extra stage overrides for both ways, e.g. train.batch_size=4")
    a = p.parse_args(argv)
    if a.quick:
        a.episodes, a.steps, a.rounds, a.logging_steps = 12, 12, 1, 4
    return a


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
    import torch

    torch.set_num_threads(a.threads)
    from svll.modeling import save_tiny_model
    from svll.pipeline.recipe import load_pipeline_config
    from svll.sim.generate import generate_dataset

    demo = load_pipeline_config(REPO / "configs" / "demo.yaml", ["output_dir=unused"])
    work = Path(tempfile.mkdtemp(prefix="svll_bench_throughput_"))
    try:
        data = generate_dataset(work / "data", episodes=a.episodes, seed=demo.data.train_seed, split="train",
                                image_size=demo.data.image_size, perturb_rate=demo.data.perturb_rate, progress=False)
        base = Path(save_tiny_model(work / "base", size=demo.model.size, seed=demo.model.seed))
        print(f"# demo Stage 2: tiny {demo.model.size}, {a.episodes} episodes ({data.n_steps} steps), {a.steps} steps "
              f"x batch 8, {demo.data.image_size} px, {torch.get_num_threads()} torch thread(s), {a.rounds} round(s), "
              f"{os.cpu_count()} CPUs", flush=True)
        runs: dict[str, list[dict[str, Any]]] = {w: [] for w in WAYS}
        for r in range(a.rounds):
            for way in (tuple(WAYS) if r % 2 == 0 else tuple(reversed(WAYS))):
                run = run_parallel if way != "old" and a.parallel > 1 else run_way
                res = run(base, work / "data" / "train.json", work, a, way, r)
                runs[way].append(res)
                perf = res["performance"]
                enc = f", encoding {perf['encode_s']:.1f} s, {perf['encoded_mib']:.0f} MiB" if perf.get("pre_encoded") else ""
                print(f"# round {r} {way}: {res['steps']} steps in {res['s']:.1f} s "
                      f"({res['steps'] / res['s']:.2f} steps/s{enc})", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    med = {w: statistics.median(x["s"] for x in rs) for w, rs in runs.items()}
    sps = {w: statistics.median(x["steps"] / x["s"] for x in rs) for w, rs in runs.items()}
    ref = runs["old"][0]["losses"]
    exact = all(x["losses"] == ref for w in ("old", "encoded") for x in runs[w])
    drift = max((abs(u - v) / max(abs(v), 1e-12) for x in runs["new"] for u, v in zip(x["losses"], ref)), default=0.0)
    close = all(len(x["losses"]) == len(ref) for x in runs["new"]) and drift <= FAST_PATH_LOSS_RTOL
    same = exact and close
    together = f" ({a.parallel} runs at once, steps/s summed)" if a.parallel > 1 else ""
    print("# median: " + ", ".join(f"{w} {med[w]:.1f} s ({sps[w]:.2f} steps/s)" for w in WAYS) + together)
    print(f"# loss curves: old = encoded bit for bit: {exact}; new within {FAST_PATH_LOSS_RTOL:g} of old: {close} "
          f"(largest relative difference {drift:.2e}); loss curves agree: {same}")
    if a.json:
        Path(a.json).write_text(json.dumps({"runs": runs, "median_s": med, "args": vars(a)}, indent=2) + "\n")
    print(f"ratio_encoded={sps['encoded'] / sps['old']:.3f}")
    print(f"ratio_steps_per_second={sps['new'] / sps['old']:.3f}")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
