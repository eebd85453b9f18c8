"""Preference-pair settings (:class:`PrefsConfig`): the pipeline's ``prefs`` section and ``svll prefs build`` alike."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from svll.config.overrides import Section
from svll.data.records import HistoryActions

__all__ = ["PrefsConfig"]


class PrefsConfig(Section):
    """How :func:`svll.preferences.build_preferences` rolls a policy out and keeps its violations as pairs."""

    episodes: int = Field(200, ge=1, description="Episode budget of the rollouts.")
    seed: int | None = Field(
        None, ge=0,
        description="First task seed of the rollouts in their split, also sampling and counterfactual seed; null: 0 "
        "(in a pipeline: right after the training episodes).",
    )
    split: Literal["train", "val"] = Field("train", description="Seed split rolled out in (never test: those are evaluation's).")
    temperature: float = Field(1.0, gt=0.0, description="Sampling temperature of the rollouts.")
    target_pairs: int = Field(400, ge=1, description="Stop once this many pairs are kept.")
    max_per_type: int | None = Field(None, ge=1, description="Cap per violation type (null: target_pairs / 4).")
    continue_with: Literal["policy", "expert"] = Field(
        "policy", description="After a step apply the sampled action (near-policy) or the expert's (DAgger-style)."
    )
    counterfactual: bool = Field(
        True, description="Fill the types the rollouts left short from expert states (marked counterfactual in the summary)."
    )
    include_invalid: bool = Field(False, description="Also keep parseable, non-executable sampled actions (invalid_action).")
    premature_termination: bool = Field(
        False,
        description="svll EXTENSION, not in the paper: also type a TaskCompleted() before the goal holds as a "
        "violation (premature_termination, the mirror image of failure to terminate) and pair it with the "
        "expert's action, from rollouts and counterfactually; the per-type cap becomes target_pairs / 5. "
        "false: the paper's four types.",
    )
    batch_size: int = Field(16, ge=1, description="Episodes live at once.")
    chunk_episodes: int = Field(32, ge=1, description="Episodes rolled out between checks of the target.")
    history_actions: HistoryActions | None = Field(
        None, description="What the rollouts' history lists (null: attempted; in a pipeline eval.history_actions, "
        "the protocol Stage 3 is judged by)."
    )

    @model_validator(mode="after")
    def _invalid_needs_policy(self) -> PrefsConfig:
        if self.include_invalid and self.continue_with != "policy":
            raise ValueError("include_invalid (--include-invalid) needs continue_with policy (--continue policy): "
                             "a non-executed action's effect is unknown")
        return self
