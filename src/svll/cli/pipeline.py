"""``svll pipeline --config FILE [--from STEP] [key=value ...] [--no-progress]``: the recipe end to end."""

from __future__ import annotations

import argparse
import shlex

from svll.cli.common import leaf
from svll.config.pipeline import STEPS

__all__ = ["add_pipeline_parser", "run_pipeline_command"]


def add_pipeline_parser(sub: argparse._SubParsersAction) -> None:
    """``svll pipeline --config FILE [--from STEP] [key=value ...] [--no-progress]``."""
    p = leaf(sub, "pipeline", help="data -> Stage 1 -> Stage 2 (+ Direct Stage 2) -> preferences -> Stage 3 -> "
                                   "evaluation -> report, resumable")
    p.add_argument("--config", required=True, help="pipeline YAML, e.g. configs/demo.yaml or configs/tiny/pipeline.yaml")
    p.add_argument("overrides", nargs="*", metavar="key=value",
                   help="dotted overrides, e.g. output_dir=runs/x stage2.overrides.train.learning_rate=5e-4")
    p.add_argument("--from", dest="from_step", default=None, metavar="STEP",
                   help=f"redo this step and every later one: {', '.join(STEPS)}, or eval (the first eval row)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars inside the steps")
    p.set_defaults(fn=run_pipeline_command)


def run_pipeline_command(args: argparse.Namespace) -> int:
    """The ``svll pipeline`` command."""
    from svll.config.pipeline import read_pipeline_config
    from svll.locks import lock_directory

    words = ["svll", "pipeline", "--config", args.config, *(["--from", args.from_step] if args.from_step else []),
             *args.overrides]
    command = " ".join(shlex.quote(w) for w in words)
    # The run directory's lock before torch is imported: a second run on it refuses in a second, not after
    # loading everything (run_pipeline's own lock is then this one).
    with lock_directory(read_pipeline_config(args.config, args.overrides).output_dir, what="run directory",
                        command=command):
        from svll.pipeline import load_pipeline_config, run_pipeline

        cfg = load_pipeline_config(args.config, args.overrides)
        run_pipeline(cfg, from_step=args.from_step, progress=not args.no_progress,
                     echo=lambda line: print(line, flush=True), command=command)
    return 0
