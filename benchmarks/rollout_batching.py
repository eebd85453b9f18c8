"""Closed-loop rollouts of a tiny hf policy: episodes per second batched versus one at a time.

Batched, every live episode advances together (one ``generate`` per step for all of them); one at a
time, each step of each episode is its own ``generate``. Both runs use the same greedy policy on the
same tasks and must give identical episodes (checked). The last line prints the ratio.

    python benchmarks/rollout_batching.py [--episodes 16] [--size xs] [--env sim] [--threads 1]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from typing import Any

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")


def timed_rollouts(policy: Any, factory: Any, tasks: list[Any], batch_size: int) -> tuple[list[Any], dict[str, float]]:
    """Run ``tasks`` closed-loop with ``batch_size`` live episodes, as ``svll eval --batch-size`` does.

    Returns:
        The episodes, and ``{"episodes", "steps", "seconds", "episodes_per_s", "steps_per_s"}``.
    """
    from svll.eval.runner import run_episodes

    start = time.perf_counter()
    episodes = run_episodes(policy, factory, tasks, progress=False, batch_size=batch_size)
    seconds = time.perf_counter() - start
    steps = sum(e.steps for e in episodes)
    return episodes, {"batch_size": batch_size, "episodes": len(episodes), "steps": steps, "seconds": seconds,
                      "episodes_per_s": len(episodes) / seconds, "steps_per_s": steps / seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=16, help="episodes per run")
    parser.add_argument("--size", default="xs", choices=["xs", "s", "m"], help="tiny model size")
    parser.add_argument("--env", default="sim", help="sim, or file.py:factory with --tasks")
    parser.add_argument("--tasks", default=None, help="task specs JSONL (needed for a file.py:factory env)")
    parser.add_argument("--seed", type=int, default=0, help="task-generation seed")
    parser.add_argument("--batch-size", type=int, default=None, help="live episodes when batched (default: all)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (1: on a shared 2-core machine more threads are slower)")
    parser.add_argument("--device", default=None, help="cuda or cpu (default: cuda when available)")
    args = parser.parse_args()

    import torch

    from svll.eval.environments import EnvOptions, build_env
    from svll.eval.policies import PolicyOptions, build_policy
    from svll.eval.runner import run_episodes
    from svll.modeling import save_tiny_model

    torch.set_num_threads(args.threads)
    setup = build_env(args.env, EnvOptions(episodes=args.episodes, seed=args.seed, tasks_file=args.tasks))
    with tempfile.TemporaryDirectory() as tmp:
        path = save_tiny_model(os.path.join(tmp, "tiny"), size=args.size, seed=0)
        policy = build_policy(f"hf:{path}", PolicyOptions(device=args.device))
        run_episodes(policy, setup.factory, setup.tasks[:1], progress=False, batch_size=1)  # warm-up

        timings = {}
        episodes = {}
        for mode, batch in (("batched", args.batch_size or len(setup.tasks)), ("one-at-a-time", 1)):
            episodes[mode], measured = timed_rollouts(policy, setup.factory, setup.tasks, batch)
            timings[mode] = measured["seconds"]
    same = [e.to_dict() for e in episodes["batched"]] == [e.to_dict() for e in episodes["one-at-a-time"]]
    steps = sum(e.steps for e in episodes["batched"])
    device = policy.model.device
    print(f"tiny {args.size} hf policy on {device}, env {args.env}: {len(setup.tasks)} episodes, {steps} steps; "
          f"identical episodes: {same}")
    for mode, seconds in timings.items():
        print(f"{mode:>14}: {len(setup.tasks) / seconds:8.2f} episodes/s  ({steps / seconds:8.1f} steps/s, {seconds:.1f}s)")
    ratio = timings["one-at-a-time"] / timings["batched"]
    print(f"batched / one-at-a-time episodes per second: {ratio:.2f}x")
    if not same:
        raise SystemExit("batched and one-at-a-time episodes differ")


if __name__ == "__main__":
    main()
