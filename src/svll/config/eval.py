"""Evaluation settings: :class:`EvalLoopConfig` (the loop and decoding, shared with the pipeline's
``eval`` section) and :class:`EvalConfig` (one ``svll eval`` run: the loop plus the policy, the
environment and its tasks). :func:`svll.eval.evaluate` runs an :class:`EvalConfig`."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal, get_args

from pydantic import Field, field_validator

from svll.config.overrides import Section
from svll.data.records import HistoryActions
from svll.envs.base import DEFAULT_OBSERVE_FRAMES, ObserveFrames

__all__ = [
    "DEFAULT_ON_API_ERROR", "DEFAULT_PROTOCOL", "check_device", "EVAL_PROTOCOLS", "EvalConfig", "EvalLoopConfig",
    "EvalProtocol", "ON_API_ERROR", "OnApiError",
]

EvalProtocol = Literal["paper", "er"]
"""``paper``: svll's loop and the paper's SR (default); ``er``: Embodied-Reasoner's evaluator loop."""

EVAL_PROTOCOLS: tuple[str, ...] = get_args(EvalProtocol)
"""The :data:`EvalProtocol` values, the default first."""

DEFAULT_PROTOCOL: EvalProtocol = "paper"

OnApiError = Literal["raise", "record"]
"""What an ``openai`` request that still fails after its retries does: ``raise`` stops the run (default);
``record`` ends that episode as an infrastructure error, counted apart and never scored."""

ON_API_ERROR: tuple[str, ...] = get_args(OnApiError)
"""The :data:`OnApiError` values, the default first."""

DEFAULT_ON_API_ERROR: OnApiError = "raise"

_DEVICE = re.compile(r"(cpu|cuda|mps|xpu|meta)(:\d+)?")


def check_device(value: str) -> str:
    """``value`` if it names a torch device (``cpu``, ``cuda``, ``cuda:1``, ``mps``); else ValueError."""
    if not isinstance(value, str) or not _DEVICE.fullmatch(value):
        raise ValueError(f"expected a device such as cpu, cuda or cuda:1, got {value!r}")
    return value


def check_spec(value: str, what: str) -> str:
    """``value`` if it reads ``file.py:name`` or ``module:name`` and a named file exists; else ValueError."""
    target, sep, attr = value.rpartition(":")
    if not sep or not target or not attr:
        raise ValueError(f"expected file.py:{what} or module:{what}, got {value!r}")
    if (target.endswith(".py") or "/" in target) and not Path(target).expanduser().is_file():
        raise ValueError(f"no file {target!r}")
    return value


class EvalLoopConfig(Section):
    """How episodes are run and decoded: the settings a pipeline's ``eval`` section and ``svll eval`` share."""

    seed: int = Field(0, ge=0, description="Seeds task generation, the random policy and sampling.")
    batch_size: int = Field(16, ge=1, description="Episodes live at once (one policy call per step covers all).")
    temperature: float = Field(0.0, ge=0.0, description="0: greedy; above 0: sampling.")
    free_decoding: bool = Field(False, description="hf: do not constrain decoding to the action grammar.")
    step_limits: dict[str, int] = Field(
        default_factory=dict,
        description="Per-category step limits over the defaults (search 22, manipulation 24, transport 30, composite 36).",
    )
    loop_k: int = Field(4, ge=1, description="Loop window: K actions, K+1 states.")
    stop_on_loop: bool = Field(False, description="End an episode at a detected loop.")
    history_actions: HistoryActions = Field(
        "attempted", description="What a policy's history lists: every parsed action, rejected ones too, or only "
        "the executed ones (the paper's h_t; a greedy policy then stalls on a rejected action)."
    )
    protocol: EvalProtocol = Field(
        DEFAULT_PROTOCOL, description="paper: svll's loop and the paper's SR; er: Embodied-Reasoner's evaluator loop "
        "(its parser, counters, step limits and stop rules). ER's own metric is reported under both."
    )
    observe_frames: ObserveFrames = Field(
        DEFAULT_OBSERVE_FRAMES, description="Observe(): 3 frames in the training data's order (left, right, back) "
        "or one stitched image (left, back, right), as Embodied-Reasoner's evaluator shows it."
    )
    device: str | None = Field(None, description="hf: cuda, cpu, cuda:1, ... (null: cuda when available, else cpu).")

    @field_validator("device")
    @classmethod
    def _device(cls, value: str | None) -> str | None:
        return None if value is None else check_device(value)

    @field_validator("step_limits")
    @classmethod
    def _positive_limits(cls, value: dict[str, int]) -> dict[str, int]:
        for category, limit in value.items():
            if not category or limit < 1:
                raise ValueError(f"expected CATEGORY: N with N >= 1, got {category}: {limit}")
        return value


class EvalConfig(EvalLoopConfig):
    """One closed-loop evaluation: a policy in an environment over a task list (``svll eval``)."""

    policy: str = Field(description="hf:PATH_OR_HUB_ID, openai:MODEL, expert, random, or file.py:function / module:function.")
    env: str = Field(
        "sim", description="sim (the built-in simulator), thor (AI2-THOR, Embodied-Reasoner's test tasks from tasks), "
        "sim-thor (those tasks in the built-in simulator, rooms from scenes), or file.py:factory."
    )
    label: str | None = Field(None, description="The run's row name in reports (null: the policy spec).")
    episodes: int | None = Field(None, ge=1, description="Episodes to run (null: every task of tasks).")
    tasks: str | None = Field(None, description="Task specs JSONL to replay (e.g. the simulator's tasks.jsonl).")
    categories: list[str] | None = Field(None, description="Keep only these task categories (null: all).")
    image_size: int | tuple[int, int] | None = Field(
        None, description="sim: frame size, PX (square) or [W, H] (null: the tasks file's, else 112)."
    )
    perturb_rate: float | None = Field(
        None, ge=0.0, le=1.0,
        description="sim: in-episode perturbation rate (null: the tasks file's, or 0.1 for generated tasks).",
    )
    labels: bool = Field(False, description="sim: write type names on the frames.")
    thor_build: str | None = Field(
        None, description="thor: a local AI2-THOR build (its thor-* executable or folder; null: $SVLL_THOR_BUILD)."
    )
    thor_platform: Literal["auto", "cloud", "x11"] = Field(
        "auto", description="thor: CloudRendering (Vulkan, headless) or an X display; auto: Vulkan when present."
    )
    thor_controller: str | None = Field(
        None, description="thor: file.py:factory or module:factory, factory(scene) -> controller (a fake, a custom backend)."
    )
    scenes: str | None = Field(
        None, description="sim-thor: folder of AI2-THOR metadata dumps (FloorPlanN.json or FloorPlanN/metadata.json)."
    )
    on_unsupported: Literal["raise", "skip"] = Field(
        "raise", description="sim-thor: tasks the built-in simulator cannot play stop the run, or are skipped (counted)."
    )
    agent_positions: str | None = Field(
        None, description="thor: Embodied-Reasoner's agent_positions.json, the poses its evaluator navigates to for "
        "the objects listed there (null: every pose computed)."
    )
    history: Literal["blocked", "full"] | None = Field(
        None, description="Prompt history channel (null: the checkpoint's saved config, else full)."
    )
    max_history: int | None = Field(None, ge=0, description="Keep only the most recent N actions in the prompt.")
    mark_failed: bool | None = Field(
        None, description="Mark the history's rejected actions ' (failed)' in the prompt (null: the checkpoint's "
        "saved config for hf, else off)."
    )
    blank_images: bool = Field(False, description="hf: feed a blank frame of the same size (control).")
    max_new_tokens: int | None = Field(None, ge=1, description="Generation budget per step.")
    dtype: Literal["float32", "bfloat16", "float16"] | None = Field(
        None, description="hf: weight dtype (null: the checkpoint's saved dtype, else float32)."
    )
    base_url: str = Field("https://api.openai.com/v1", description="openai: the endpoint root.")
    api_key_env: str = Field("OPENAI_API_KEY", description="openai: environment variable holding the key.")
    timeout: float = Field(60.0, gt=0, description="openai: seconds per request.")
    retries: int = Field(4, ge=0, description="openai: retries per request (exponential backoff).")
    concurrency: int = Field(8, ge=1, description="openai: requests in flight at once.")
    on_api_error: OnApiError = Field(
        DEFAULT_ON_API_ERROR, description="openai: a request that still fails after its retries (an HTTP error, a "
        "reply that is not a chat completion with a message) stops the run (raise), or ends that episode as an "
        "infrastructure error, counted apart in the results and never scored (record)."
    )

    @field_validator("base_url")
    @classmethod
    def _url(cls, value: str) -> str:
        if not value.startswith(("http://", "https://")) or any(c.isspace() for c in value):
            raise ValueError(f"expected an http:// or https:// URL, got {value!r}")
        return value

    @field_validator("thor_controller")
    @classmethod
    def _controller(cls, value: str | None) -> str | None:
        return None if value is None else check_spec(value, "factory")

    @field_validator("thor_build", "agent_positions", "tasks")
    @classmethod
    def _existing(cls, value: str | None) -> str | None:
        # checked whether or not the environment reads it: a mistyped path is never silently ignored
        if value is not None and not Path(value).expanduser().exists():
            raise ValueError(f"no such file or folder {value!r}")
        return value

    @field_validator("scenes")
    @classmethod
    def _folder(cls, value: str | None) -> str | None:
        if value is not None and not Path(value).expanduser().is_dir():
            raise ValueError(f"expected a folder of AI2-THOR metadata dumps, got {value!r}")
        return value
