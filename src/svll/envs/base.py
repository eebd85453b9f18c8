"""The environment protocol that evaluation, preference building and the simulator share.

An :class:`Env` plays one episode at a time: ``reset(task)`` gives the first
:class:`Observation`; ``step(action)`` applies one action and gives the next observation and a
:class:`StepInfo`. Before each action, :meth:`Env.oracle` answers the questions that scoring needs
(DESIGN §7) as an :class:`Oracle`: facts about the *current* state, computed by the environment
from its full state, never shown to the policy.

The violation rules of DESIGN §7 are pure functions of an :class:`Oracle` and the action taken
(``svll.eval.violations``), so the built-in simulator and the AI2-THOR adapter are scored by the
same code. This module imports neither torch nor transformers.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

__all__ = ["Env", "EnvTask", "Observation", "Oracle", "StepInfo"]


@dataclass(frozen=True)
class EnvTask:
    """One task an environment can be reset to.

    Attributes:
        task_id: a stable identifier (the simulator uses ``"<seed>-<category>"``).
        instruction: the text given to the agent, e.g. ``"Put the Apple in the Fridge."``.
        category: ``search``, ``manipulation``, ``transport`` or ``composite``.
        seed: the seed that builds the scene (simulator) or ``None``.
        expert_length: the expert's action count from the start state (``l_i`` of SPL), TaskCompleted
            included; ``None`` where unknown until reset.
        spec: everything else the environment needs to rebuild the task (scene name, goal, ...).
    """

    task_id: str
    instruction: str
    category: str
    seed: int | None = None
    expert_length: int | None = None
    spec: dict[str, Any] = field(default_factory=dict)


@dataclass
class Observation:
    """What the policy sees after a reset or a step.

    Attributes:
        images: the current frame(s), ``PIL.Image.Image`` objects; one normally, three after
            ``Observe()`` (left, back, right) where the environment renders those.
        feedback: the environment's message about the last action ("" after a reset); a failed action
            says why it failed.
        executable: whether the last action was executed (``True`` after a reset).
    """

    images: list[Any]
    feedback: str = ""
    executable: bool = True


@dataclass(frozen=True)
class StepInfo:
    """What ``step`` reports beside the observation.

    Attributes:
        action: the canonical text of the action applied, or ``None`` when the policy's output did
            not parse (an invalid action: the world is unchanged).
        executable: whether it was executed (``False`` for an unparseable or failed action).
        done: the episode ended because the action was ``TaskCompleted()``.
        state_key: a hash of the world state after the action (agent place, held object, object
            states); the loop detector compares these.
    """

    action: str | None
    executable: bool
    done: bool
    state_key: str


@dataclass(frozen=True)
class Oracle:
    """Facts about the current state that scoring needs (DESIGN §7), before the next action.

    The *sub-goal object* is the object the task still needs to pick (or toggle); once it is held,
    the sub-goal is the receptacle it must be placed in.

    Attributes:
        goal_satisfied: the task's goal holds now (for a search task: the target is visible at the
            agent's receptacle; pick: held; toggle: on; transport: in the goal receptacle).
        subgoal_object: the object type the task still needs to pick or toggle, or ``None`` when
            it is held (or nothing is left to do).
        subgoal_receptacle: the receptacle the held sub-goal object must be placed in, or ``None``.
        interaction_ready: the next interaction the task needs with the sub-goal object (pick it,
            or toggle it) is executable right here: it is visible at the agent's receptacle and,
            for a pick, the hand is free.
        visible_elsewhere_at: the receptacle where the sub-goal object is visible in the current
            observation but not at the agent's receptacle, else ``None``.
        place_ready: the agent holds the sub-goal object at the goal receptacle and that receptacle
            is ready (open if openable).
        expert_action: the canonical action the expert takes from this state.
        state_key: a hash of the current world state (as in :class:`StepInfo`).
        history_expert: ``history_expert(history) -> action``: the expert's action when it has
            exactly a trained policy's inputs (this state's frames and the policy's action history,
            canonical texts: no earlier frame, no word of which actions were rejected), computed on
            demand (only the policy that plays it pays for it); ``None`` where the environment
            cannot tell (only the simulator can). See :meth:`history_expert_action`.
    """

    goal_satisfied: bool
    subgoal_object: str | None
    subgoal_receptacle: str | None
    interaction_ready: bool
    visible_elsewhere_at: str | None
    place_ready: bool
    expert_action: str
    state_key: str
    history_expert: Callable[[Sequence[str]], str] | None = field(default=None, repr=False, compare=False)

    def history_expert_action(self, history: Sequence[str]) -> str | None:
        """The history-only expert's canonical action from this state given the policy's ``history``
        (the runner's, so it lists exactly what a trained policy's prompt would), or ``None`` (see
        ``history_expert``)."""
        return self.history_expert(history) if self.history_expert is not None else None


@runtime_checkable
class Env(Protocol):
    """An embodied environment that plays one episode at a time."""

    @property
    def known_objects(self) -> tuple[str, ...]:
        """Every object and receptacle type an action may name (the action grammar's arguments)."""
        ...

    def reset(self, task: EnvTask) -> Observation:
        """Start ``task`` from its start state and return the first observation."""
        ...

    def step(self, action: str | None) -> tuple[Observation, StepInfo]:
        """Apply one action (canonical text, or ``None`` for unparseable output)."""
        ...

    def oracle(self) -> Oracle:
        """Scoring facts about the current state; never shown to the policy."""
        ...
