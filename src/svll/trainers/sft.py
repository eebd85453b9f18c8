"""Stages 1 and 2: supervised fine-tuning of the next action, vision encoder frozen.

Built on ``transformers.Trainer`` with svll's own collator: the prompt format, the label mask and the
image handling are svll's, so nothing of trl's SFT defaults (bf16, gradient checkpointing, a
1024-token cut that can fall inside image tokens) applies unasked. Precision, checkpointing and
max length come from the config, explicitly.

Cost (DESIGN §8): the frozen vision encoder runs under ``no_grad`` (``freeze_vision_encoder``), and
the collator's ``logits_to_keep`` sends only the positions that predict a target token through the
LM head — a handful per step against a prompt of hundreds of image and text tokens — while the loss
stays the model's own (``benchmarks/sft_vs_trl.py`` measures the step against trl's ``SFTTrainer``).
"""

from __future__ import annotations

import logging
import random
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from transformers import Trainer, set_seed

from svll.config import SFTStageConfig, save_config
from svll.data.collator import SFTCollator, StepEncoder
from svll.data.filters import apply_filter
from svll.data.records import Step
from svll.data.sources import load_steps
from svll.errors import SvllError
from svll.eval.offline import predict_actions
from svll.losses import sft_token_loss
from svll.modeling import apply_freeze, load_model_and_processor
from svll.trainers.args import to_training_arguments
from svll.trainers.common import (
    ResumeFullWeightsMixin,
    StopOnNonFiniteLoss,
    images_kwargs,
    loss_log,
    records_dataset,
    write_report,
)


class SFTTrainer(ResumeFullWeightsMixin, Trainer):
    """``transformers.Trainer`` with a token mean over the global batch, and a resume that restores the
    full weights (see the mixin).

    Qwen2.5-VL declares ``accepts_loss_kwargs = False``, so the stock Trainer takes each micro-batch's own
    token mean: under gradient accumulation or several ranks, micro-batches with fewer target tokens weigh
    more than in one big batch. :func:`svll.losses.sft_token_loss`, passed as ``compute_loss_func``,
    divides by the target-token count of the whole global batch instead, so a 2-rank run follows the
    1-rank loss curve with the same global batch (tests/test_distributed.py).
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("compute_loss_func", _sft_loss)
        super().__init__(*args, **kwargs)


def _sft_loss(outputs: Any, labels: Any, num_items_in_batch: Any = None) -> Any:
    return sft_token_loss(outputs.logits, labels, num_items_in_batch)


log = logging.getLogger("svll.sft")


def split_by_episode(steps: list[Step], eval_fraction: float, seed: int) -> tuple[list[Step], list[Step]]:
    """Hold out whole episodes (never single steps of a training episode). Returns ``(train, eval)``."""
    if eval_fraction <= 0:
        return steps, []
    episodes = sorted({s.episode_id for s in steps})
    random.Random(seed).shuffle(episodes)
    n_eval = max(1, round(len(episodes) * eval_fraction)) if len(episodes) > 1 else 0
    held = set(episodes[:n_eval])
    return [s for s in steps if s.episode_id not in held], [s for s in steps if s.episode_id in held]


@dataclass
class SFTResult:
    """What a stage run produced."""

    output_dir: str
    report: dict[str, Any]


def run_sft(cfg: SFTStageConfig, *, progress: bool = True) -> SFTResult:
    """Run Stage 1 or Stage 2 from a validated config; returns the output dir and the run report.

    The final model, its processor, ``svll_config.yaml``, ``train_report.json`` and the loss log are
    written to ``cfg.output_dir``.
    """
    set_seed(cfg.seed)
    out = Path(cfg.output_dir)

    # Model: everything but the vision encoder trains (all of it with freeze.vision_encoder=false).
    model, processor = load_model_and_processor(
        cfg.model.name_or_path,
        dtype=cfg.model.dtype,
        trust_remote_code=cfg.model.trust_remote_code,
        attn_implementation=cfg.model.attn_implementation,
    )
    trainable = apply_freeze(model, vision_encoder=cfg.freeze.vision_encoder, train_merger=cfg.freeze.train_merger)
    log.info("%s: %s", cfg.stage, trainable)

    # Data: read, filter, hold out episodes.
    loaded = load_steps(
        cfg.data.train_file, format=cfg.data.format, image_root=cfg.data.image_root, on_error=cfg.data.on_error
    )
    log.info("%s", loaded.summary())
    filtered = apply_filter(cfg.data.filter, loaded.steps)
    log.info("filter %r kept %d steps, dropped %d", filtered.name, filtered.n_kept, filtered.n_dropped)
    train_steps, eval_steps = split_by_episode(filtered.kept, cfg.data.eval_fraction, cfg.seed)
    if cfg.data.max_samples is not None:
        train_steps = train_steps[: cfg.data.max_samples]
    if not train_steps:
        raise SvllError(f"{cfg.data.train_file}: no training steps left after filter {cfg.data.filter!r}")
    encoder = StepEncoder(
        processor,
        history=cfg.prompt.history,
        max_history=cfg.prompt.max_history,
        use_thoughts=cfg.prompt.use_thoughts,
        system=cfg.prompt.system,
        max_length=cfg.train.max_length,
        images_kwargs=images_kwargs(cfg.model),
    )

    # Train.
    args = to_training_arguments(cfg)
    args.disable_tqdm = not progress
    trainer = SFTTrainer(
        model=model,
        args=args,
        train_dataset=records_dataset([s.to_dict() for s in train_steps], [s.images for s in train_steps]),
        # Logits only where a target token is predicted: the same loss, a fraction of the LM-head cost.
        data_collator=SFTCollator(encoder, targets_only=True),
        callbacks=[StopOnNonFiniteLoss()],
    )
    result = trainer.train(resume_from_checkpoint=True if cfg.train.resume else None)

    # Save: the model, its processor and the resolved config, side by side.
    trainer.save_model(str(out))
    processor.save_pretrained(str(out))
    save_config(cfg, out)

    # Evaluate: greedy next-action accuracy on held-out episodes.
    report: dict[str, Any] = {
        "stage": cfg.stage,
        "data": {
            "source": loaded.source,
            "records": loaded.n_records,
            "skipped_records": loaded.n_skipped,
            "failed_actions": loaded.n_failed_actions,
            "steps": len(loaded.steps),
            "filter": filtered.name,
            "kept": filtered.n_kept,
            "dropped": filtered.n_dropped,
            "train_steps": len(train_steps),
            "eval_steps": len(eval_steps),
        },
        "parameters": {"trainable": trainable.trainable, "frozen": trainable.frozen},
        "train": {"global_step": result.global_step, "train_loss": result.training_loss},
        "losses": loss_log(trainer.state.log_history),
    }
    if eval_steps:
        preds = predict_actions(model, encoder, eval_steps, batch_size=cfg.train.batch_size, progress=progress)
        report["eval"] = {"n": preds.n, "action_accuracy": preds.accuracy, "parse_rate": preds.parse_rate}
        log.info("held-out next-action accuracy %.3f over %d steps", preds.accuracy, preds.n)
    write_report(out, report)
    return SFTResult(str(out), report)
