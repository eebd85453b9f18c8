"""What a policy is: a batch of (images, task, history) in, one action text per input out."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

from svll.config.eval import DEFAULT_ON_API_ERROR
from svll.data.records import HISTORY_FAILED, Step
from svll.envs.base import Oracle

__all__ = ["InfraFailure", "Policy", "PolicyInput", "PolicyOptions"]

@dataclass(frozen=True)
class InfraFailure:
    """A policy's answer for an input its backend could not answer, where told to record it (``on_api_error``
    ``record``) rather than raise: the runner ends that episode as an infrastructure error, never scored as the
    model's action.

    Attributes:
        message: what failed: the request (model, endpoint, episode, step) and the reply.
    """

    message: str


@dataclass(frozen=True)
class PolicyInput:
    """What a policy sees at one step of one episode.

    Attributes:
        images: the current frame(s) (PIL images).
        task: the instruction.
        history: canonical texts of the actions taken so far in this episode (unparseable outputs left out).
        known_objects: the environment's object types (the action grammar's arguments).
        episode_id: identifies the episode (seeds per-episode randomness, so batching cannot change it).
        step: the 0-based index of this step in its episode.
        oracle: the environment's scoring facts; filled only for a policy whose ``uses_oracle`` is true
            (the expert), ``None`` for every other policy.
        history_failed: indices into ``history`` of the actions the environment rejected, ascending
            (only an ``attempted`` history holds any).
    """

    images: list[Any]
    task: str
    history: list[str]
    known_objects: tuple[str, ...]
    episode_id: str = ""
    step: int = 0
    oracle: Oracle | None = None
    history_failed: tuple[int, ...] = ()

    def to_step(self, images: list[Any] | None = None, meta: dict[str, Any] | None = None) -> Step:
        """This input as a prompt :class:`~svll.data.records.Step` (no action), ``history_failed`` in its meta.

        Args:
            images: the step's images instead of :attr:`images` (e.g. saved paths, blanked frames).
            meta: more meta keys.
        """
        extra = {HISTORY_FAILED: list(self.history_failed)} if self.history_failed else {}
        return Step(episode_id=self.episode_id, step=self.step, task=self.task,
                    images=list(self.images if images is None else images), history=list(self.history), action="",
                    meta={**(meta or {}), **extra})


@runtime_checkable
class Policy(Protocol):
    """A planner under evaluation.

    Attributes:
        name: the spec it was built from (shown in reports).
        uses_oracle: whether it must be given the oracle (only the expert).
    """

    name: str
    uses_oracle: bool

    def act(self, inputs: Sequence[PolicyInput]) -> Sequence[str | InfraFailure]:
        """One action text per input, in order (the runner parses it leniently; anything but a string or an
        :class:`InfraFailure` is an error)."""
        ...


@dataclass
class PolicyOptions:
    """Options the policy kinds read; each kind ignores those that are not its own.

    Attributes:
        seed: seeds the random policy and temperature sampling.
        temperature: 0 for greedy decoding; above 0 samples (``hf``, ``openai``).
        history: ``"blocked"`` or ``"full"``; ``None``: the checkpoint's saved prompt format (``hf``), else ``full``.
        max_history: keep only the most recent actions in the prompt; ``None``: the checkpoint's, else all.
        mark_failed: mark the history's rejected actions ``(failed)``; ``None``: the checkpoint's (``hf``), else off.
        free_decoding: ``hf``: do not constrain decoding to the action grammar.
        blank_images: ``hf``: feed a blank frame of the same size instead of each observation.
        max_new_tokens: generation budget; ``None``: the longest legal action when constrained, else 48.
        device: ``hf``: ``"cuda"``, ``"cpu"``, ...; ``None``: CUDA when available.
        dtype: ``hf``: ``float32``, ``bfloat16``, ``float16``; ``None``: the checkpoint's saved dtype, else float32.
        base_url: ``openai``: the endpoint root, e.g. ``http://localhost:8000/v1``.
        api_key_env: ``openai``: the environment variable holding the API key (none sent when unset).
        timeout: ``openai``: seconds per HTTP request.
        retries: ``openai``: further attempts after a failed request (connection error, 408, 429, 5xx, a
            reply that is not a chat completion with a message).
        concurrency: ``openai``: requests in flight at once.
        on_api_error: ``openai``: a request that fails after its retries stops the run (``raise``) or is
            answered with an :class:`InfraFailure` (``record``; :data:`svll.config.eval.OnApiError`).
        extra: anything else a user policy might want.
    """

    seed: int = 0
    temperature: float = 0.0
    history: str | None = None
    max_history: int | None = None
    mark_failed: bool | None = None
    free_decoding: bool = False
    blank_images: bool = False
    max_new_tokens: int | None = None
    device: str | None = None
    dtype: str | None = None
    base_url: str = "https://api.openai.com/v1"
    api_key_env: str = "OPENAI_API_KEY"
    timeout: float = 60.0
    retries: int = 4
    concurrency: int = 8
    on_api_error: str = DEFAULT_ON_API_ERROR
    extra: dict[str, Any] = field(default_factory=dict)
