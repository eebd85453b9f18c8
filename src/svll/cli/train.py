"""``svll train`` and ``python -m svll.train``: ``{stage1,stage2,stage3} --config FILE [key=value ...]``.

Each stage reads a YAML config, applies dotted ``key=value`` overrides, and writes its model and the
resolved config to ``output_dir``. Errors in configs or data print one line and exit with status 2
(``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse

from svll.cli.common import Parser, guarded, leaf, parse_args_with_overrides

__all__ = ["STAGES", "add_stage_arguments", "add_train_parser", "main", "run_stage_command"]

STAGES: dict[str, str] = {
    "stage1": "Stage 1, spatial grounding: SFT on the spatial subset, history blocked, vision frozen.",
    "stage2": "Stage 2, temporal reasoning: SFT on every step, history unlocked, from the Stage 1 output.",
    "stage3": "Stage 3, alignment: LoRA + Bias-DPO on preference pairs, from the Stage 2 output.",
}


def add_stage_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments every stage takes (shared by ``python -m svll.train`` and ``svll train``)."""
    sub = parser.add_subparsers(dest="stage", required=True, metavar="{" + ",".join(STAGES) + "}")
    for name, help_text in STAGES.items():
        p = leaf(sub, name, help=help_text, description=help_text)
        p.add_argument("--config", required=True, help=f"stage YAML, e.g. configs/tiny/{name}.yaml")
        p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. train.max_steps=10")
        p.add_argument("--no-progress", action="store_true", help="no progress bars")
        p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in output_dir")
    parser.set_defaults(fn=run_stage_command)


def add_train_parser(sub: argparse._SubParsersAction) -> None:
    """``svll train {stage1,stage2,stage3} --config FILE [key=value ...]``."""
    add_stage_arguments(sub.add_parser("train", help="run a training stage"))


def run_stage_command(args: argparse.Namespace) -> int:
    """Run the stage named by ``args.stage``; returns the exit status."""
    from svll.config import load_config
    from svll.trainers.stages import run_stage

    overrides = list(args.overrides) + (["train.resume=true"] if getattr(args, "resume", False) else [])
    cfg = load_config(args.config, overrides, stage=args.stage)
    result = run_stage(cfg, progress=not args.no_progress)
    loss = result.report["train"]["train_loss"]
    if cfg.stage == "stage3":
        print(f"stage3: adapter saved to {result.output_dir} (final loss {loss:.4f})")
        return 0
    ev = result.report.get("eval")
    summary = f"{cfg.stage}: model saved to {result.output_dir} (final loss {loss:.4f}"
    summary += f", held-out next-action accuracy {ev['action_accuracy']:.3f} on {ev['n']} steps)" if ev else ")"
    print(summary)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m svll.train``."""
    from svll.progress import quiet_library_bars

    quiet_library_bars()
    parser = Parser(prog="python -m svll.train", description=__doc__.split("\n\n")[0])
    add_stage_arguments(parser)
    args = parse_args_with_overrides(parser, argv)
    return guarded(run_stage_command, args)
