"""Does the simulator make a model look? The same tiny model trained on real frames and on blank frames.

Both runs use the same generated training episodes, the same prompt (task + full history), the same
model, steps and seed: the pipeline config's Direct Stage 2 recipe (``configs/demo.yaml`` by default:
its model size, data settings, and Stage-2 freeze, prompt and training settings). Only the pixels
differ: the blind run sees one blank frame of the same size at every step (in training and in
evaluation). Each is then evaluated closed-loop on the same held-out test-split tasks. If history
alone decided the next action, the two would succeed equally often; the issue's target is
``SR(blank) <= 0.5 * SR(real)``. The last line prints the ratio.

    python benchmarks/vision_necessity.py [--config configs/demo.yaml] [--eval-episodes 60] [KEY=VALUE ...]

KEY=VALUE pairs override the pipeline config, e.g. ``stage2.overrides.train.max_steps=600``.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default=str(REPO / "configs" / "demo.yaml"), help="pipeline config of the recipe")
    parser.add_argument("--eval-episodes", type=int, default=None, help="held-out closed-loop episodes (default: the config's)")
    parser.add_argument("--out", default=None, help="keep the runs here (default: a temporary directory)")
    parser.add_argument("overrides", nargs="*", help="KEY=VALUE overrides of the pipeline config")
    args = parser.parse_args()

    import torch
    from PIL import Image

    from svll.data.embodied_reasoner import read_embodied_reasoner
    from svll.data.records import write_steps
    from svll.eval.environments import EnvOptions, build_env
    from svll.eval.policies import PolicyOptions, build_policy
    from svll.eval.results import build_results
    from svll.eval.runner import DEFAULT_STEP_LIMITS, run_episodes
    from svll.modeling import save_tiny_model
    from svll.pipeline import load_pipeline_config, resolve_stage_configs
    from svll.sim.generate import generate_dataset
    from svll.trainers.sft import run_sft

    root = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="svll_vision_"))
    root.mkdir(parents=True, exist_ok=True)
    cfg = load_pipeline_config(args.config, [*args.overrides, f"output_dir={root / 'pipeline'}"])
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    recipe = resolve_stage_configs(cfg, source=args.config)["direct_stage2"]
    eval_episodes = args.eval_episodes or cfg.eval.episodes
    t0 = time.perf_counter()
    d = cfg.data
    generate_dataset(root / "data", episodes=d.train_episodes, seed=d.train_seed, image_size=d.image_size,
                     perturb_rate=d.perturb_rate, mistake_rate=d.mistake_rate, categories=d.categories,
                     labels=d.labels, progress=False)
    steps = read_embodied_reasoner(root / "data" / "train.json").steps
    write_steps(steps, root / "real.jsonl")
    blank = root / "blank.png"
    with Image.open(steps[0].images[0]) as first:
        Image.new("RGB", first.size, (0, 0, 0)).save(blank)
    for s in steps:
        s.images = [str(blank)] * len(s.images)
    write_steps(steps, root / "blank.jsonl")
    base = save_tiny_model(root / "base", size=cfg.model.size, seed=cfg.model.seed)
    t = recipe.train
    print(f"recipe: {args.config} Direct Stage 2 ({cfg.model.size}, {t.max_steps} steps x {t.batch_size}, "
          f"lr {t.learning_rate}, vision encoder {'frozen' if recipe.freeze.vision_encoder else 'trained'}); "
          f"data: {d.train_episodes} episodes, {len(steps)} steps ({time.perf_counter() - t0:.0f}s)", flush=True)

    generate_dataset(root / "test", episodes=eval_episodes, seed=cfg.eval.seed, split="test", image_size=d.image_size,
                     labels=d.labels, categories=d.categories, perturb_rate=d.perturb_rate, tasks_only=True,
                     progress=False)
    setup = build_env("sim", EnvOptions(tasks_file=str(root / "test" / "tasks.jsonl")))
    rows = {}
    for name in ("real", "blank"):
        t = time.perf_counter()
        run = recipe.model_copy(deep=True)
        run.model.name_or_path, run.output_dir = str(base), str(root / name)
        run.data.train_file, run.data.format, run.data.eval_fraction = str(root / (name + ".jsonl")), "steps", 0.0
        run.train.save_steps = max(run.train.max_steps, 1) + 1
        report = run_sft(run, progress=False).report
        train_s = time.perf_counter() - t
        policy = build_policy(f"hf:{root / name}", PolicyOptions(seed=cfg.eval.seed, blank_images=name == "blank"))
        episodes = run_episodes(policy, setup.factory, setup.tasks, progress=False, batch_size=cfg.eval.batch_size,
                                step_limits={**DEFAULT_STEP_LIMITS, **cfg.eval.step_limits}, loop_k=cfg.eval.loop_k)
        res = build_results(episodes, policy=f"hf:{root / name}", env="sim", seed=cfg.eval.seed, label=name)
        rows[name] = (res["metrics"]["SR"], res["metrics"]["VAR"], report["losses"][-1]["loss"], train_s)
        sr, var, loss, secs = rows[name]
        print(f"{name:>5}: final loss {loss:.3f}, SR {100 * sr['value']:.1f}% "
              f"[{100 * sr['ci95'][0]:.1f}, {100 * sr['ci95'][1]:.1f}] on {sr['n']} episodes, "
              f"VAR {100 * var['value']:.1f}%  (trained {secs:.0f}s)", flush=True)
        (root / f"{name}_results.json").write_text(json.dumps(res["metrics"], indent=1))
    real, blind = rows["real"][0]["value"], rows["blank"][0]["value"]
    ratio = blind / real if real > 0 else float("inf")
    print(f"runs in {root}; total {time.perf_counter() - t0:.0f}s")
    print(f"SR_real={real:.3f} SR_blank={blind:.3f} ratio_blank_over_real={ratio:.3f}")


if __name__ == "__main__":
    main()
