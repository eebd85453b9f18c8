"""One episode: the world, its rules, perturbations and the expert's memory, stepped together.

:class:`Simulation` is the pure-Python engine behind :class:`svll.envs.sim.SimEnv` and the data
generator. It knows nothing about pixels: observations are :class:`~svll.sim.views.View` tuples.
"""

from __future__ import annotations

import functools
import random
from dataclasses import dataclass, field

from svll.actions import Action
from svll.sim.expert import Belief, Decision, decide, history_plan, ranked_receptacles
from svll.sim.rules import apply_action, check_action
from svll.sim.scenes import Instance, sample_instance
from svll.sim.tasks import STEP_LIMITS, Task
from svll.sim.views import View, current_views
from svll.sim.world import Scene, SimError, SimState, derive_rng

__all__ = [
    "MAX_MISTAKES",
    "MAX_PERTURBATIONS",
    "ExpertEpisode",
    "ExpertStep",
    "SimError",
    "Simulation",
    "StepResult",
    "make_instance",
    "run_expert",
]

MAX_PERTURBATIONS = 2
"""At most this many perturbations happen in one episode, so every task stays solvable in its limit."""

LENGTH_MARGIN = 6
"""An instance is redrawn when its unperturbed expert episode is longer than the step limit minus this."""

MAX_ATTEMPTS = 64

MAX_MISTAKES = 3
"""At most this many deliberate mistakes in one recovery demonstration (see :func:`run_expert`)."""


@dataclass(frozen=True)
class StepResult:
    """What one step did.

    Attributes:
        action: the action applied, or ``None`` for unparseable output.
        executed: whether it was executed.
        feedback: what happened, or why it failed.
        done: the action was ``TaskCompleted()``.
        perturbation: what changed in the world on its own after the action (shown only in the next
            frame, never in the feedback), or ``None``.
    """

    action: Action | None
    executed: bool
    feedback: str
    done: bool
    perturbation: str | None = None


@dataclass
class Simulation:
    """A running episode.

    Args:
        instance: the task in its room (from :func:`make_instance`).
        perturb_rate: the chance, after each executed action, that a door at the agent's receptacle
            swings shut or an object in view there is moved elsewhere (at most
            :data:`MAX_PERTURBATIONS` an episode).

    ``history`` lists every action taken so far, executed or not (output that did not parse left
    out), as a policy's history lists them.
    """

    instance: Instance
    perturb_rate: float = 0.0
    state: SimState = field(init=False)
    belief: Belief = field(init=False)
    n_actions: int = field(init=False, default=0)
    n_perturbations: int = field(init=False, default=0)
    done: bool = field(init=False, default=False)
    history: list[Action] = field(init=False, default_factory=list)
    _decision: Decision | None = field(init=False, default=None, repr=False)
    _views: tuple[View, ...] | None = field(init=False, default=None, repr=False)

    def __post_init__(self) -> None:
        if not 0.0 <= self.perturb_rate <= 1.0:
            raise SimError(f"perturb_rate must be in [0, 1], got {self.perturb_rate}")
        self.state = self.instance.start.clone()
        self.belief = Belief(types=self.instance.scene.types)
        self.belief.update(self.views(), self.state.place)

    @property
    def scene(self) -> Scene:
        """The room."""
        return self.instance.scene

    @property
    def task(self) -> Task:
        """The task."""
        return self.instance.task

    def views(self) -> tuple[View, ...]:
        """The frames of the current observation (computed once per state: the observation, the oracle, the
        expert and the legal objects all read them)."""
        if self._views is None:
            self._views = current_views(self.instance.scene, self.state)
        return self._views

    def state_changed(self) -> None:
        """Forget what was computed from the state (the frames, the expert's decision): for code that edits
        :attr:`state` by hand; :meth:`step` does it itself."""
        self._decision = None
        self._views = None

    def goal_satisfied(self) -> bool:
        """Whether the task's goal holds now."""
        return self.instance.task.goal_satisfied(self.state)

    def expert(self) -> Decision:
        """The expert's decision from the current state (computed once per state)."""
        if self._decision is None:
            self._decision = decide(self.belief, self.instance.task, self.views(), self.instance.scene.receptacles)
        return self._decision

    def history_expert(self) -> Action:
        """The expert's choice with only a trained policy's inputs: the current frames and the
        action history (:func:`~svll.sim.expert.history_belief`), no memory of earlier frames and no
        word of which actions were rejected."""
        return history_plan(self.views(), self.state.place, self.instance.task, self.history, self.instance.scene.types)

    def step(self, action: Action | None) -> StepResult:
        """Apply one action, then maybe a perturbation.

        Args:
            action: the action, or ``None`` for output that did not parse (an invalid action).

        Returns:
            What happened.

        Raises:
            SimError: the episode already ended with ``TaskCompleted()``.
        """
        if self.done:
            raise SimError("the episode is over (TaskCompleted() was taken); reset for a new one")
        index = self.n_actions
        self.n_actions += 1
        self.state_changed()
        if action is None:
            return StepResult(None, False, "Invalid action: write one action such as Navigate(CounterTop).", False)
        outcome = apply_action(self.instance.scene, self.state, action)
        self.history.append(action)
        if not outcome.executed:
            return StepResult(action, False, outcome.feedback, False)
        if action.verb == "TaskCompleted":
            self.done = True
            return StepResult(action, True, outcome.feedback, True)
        self.belief.note(action)
        perturbation = None
        if action.verb != "Observe":
            perturbation = self._perturb(index)
        self.belief.update(self.views(), self.state.place, observed=action.verb == "Observe")
        return StepResult(action, True, outcome.feedback, False, perturbation)

    def _perturb(self, index: int) -> str | None:
        if self.perturb_rate <= 0.0 or self.n_perturbations >= MAX_PERTURBATIONS:
            return None
        rng = derive_rng("svll.sim.perturb", self.instance.seed, self.instance.category, index)
        if rng.random() >= self.perturb_rate:
            return None
        state, scene = self.state, self.instance.scene
        place = state.place
        if place is None:
            return None
        atoms = self.instance.task.atoms
        # Objects already where the task wants them stay put, so a finished part stays finished;
        # nothing is moved into its goal receptacle either, where the agent could not see it arrive.
        done = {a.target for a in atoms if a.kind == "in" and a.holds(state)}
        goals = {(a.target, a.receptacle) for a in atoms if a.kind == "in"}
        options: list[tuple[str, str]] = []
        types = scene.types
        if types.is_openable(place) and state.is_open[place] and not state.is_on.get(place, False):
            options.append(("door", place))
        destinations: dict[str, list[str]] = {}
        for obj in state.visible_at(place):
            dests = [
                r for r in types.ranked(obj)
                if r != place and r in scene.sectors and (obj, r) not in goals
            ]
            if obj not in done and dests:
                options.append(("move", obj))
                destinations[obj] = dests
        if not options:
            return None
        kind, what = rng.choice(options)
        self.n_perturbations += 1
        if kind == "door":
            state.is_open[what] = False
            return f"{what} swung shut"
        dest = rng.choice(destinations[what])
        state.location[what] = dest
        return f"{what} moved to {dest}"


@dataclass(frozen=True)
class ExpertStep:
    """One step of an expert episode.

    Attributes:
        views: the frames the expert saw before acting.
        decision: its action, thought and ``decidable_from_frame`` flag.
        result: what the action did.
        mistake: a deliberate mistake of a recovery demonstration, not the expert's choice (never a
            training target; the later steps' history holds it, as a policy's own slip would be).
    """

    views: tuple[View, ...]
    decision: Decision
    result: StepResult
    mistake: bool = False


@dataclass(frozen=True)
class ExpertEpisode:
    """The expert's episode on one instance.

    Attributes:
        instance: the task in its room.
        steps: the steps, ``TaskCompleted()`` last.
        success: the goal held when it ended with ``TaskCompleted()``.
        perturb_rate: the perturbation rate it ran with.
        mistake_rate: the mistake rate it ran with.
    """

    instance: Instance
    steps: tuple[ExpertStep, ...]
    success: bool
    perturb_rate: float
    mistake_rate: float = 0.0

    @property
    def actions(self) -> list[str]:
        """Canonical action texts, in order."""
        return [s.decision.action.text for s in self.steps]


def run_expert(
    instance: Instance, *, perturb_rate: float = 0.0, max_steps: int | None = None, mistake_rate: float = 0.0
) -> ExpertEpisode:
    """Play the expert on ``instance``.

    With ``mistake_rate > 0`` the episode is a *recovery demonstration* (DART-style noise injection):
    before an expert step, with that chance (at most :data:`MAX_MISTAKES` an episode), a mistake a
    learnt policy typically makes is taken instead (:func:`mistake_action`: navigating to a plausible
    receptacle not seen yet, repeating the previous action, or a detour to another seen receptacle),
    whether or not the rules accept it; the expert then carries on from wherever that left it. The
    mistake steps are marked (:attr:`ExpertStep.mistake`) so that training never imitates them,
    while the later steps' history holds them, as closed-loop history holds a policy's own slips.

    Args:
        instance: the task in its room.
        perturb_rate: see :class:`Simulation`.
        max_steps: stop after this many actions (default: twice the category's step limit).
        mistake_rate: the chance of a mistake before each expert step.

    Returns:
        The episode.

    Raises:
        SimError: ``mistake_rate`` outside [0, 1].
    """
    if not 0.0 <= mistake_rate <= 1.0:
        raise SimError(f"mistake_rate must be in [0, 1], got {mistake_rate}")
    sim = Simulation(instance, perturb_rate)
    limit = max_steps if max_steps is not None else 2 * STEP_LIMITS[instance.category]
    steps: list[ExpertStep] = []
    success = False
    n_mistakes = 0
    while len(steps) < limit:
        views = sim.views()
        if mistake_rate > 0.0 and n_mistakes < MAX_MISTAKES:
            rng = derive_rng("svll.sim.mistake", instance.seed, instance.category, len(steps))
            previous = steps[-1].decision.action if steps else None
            slip = mistake_action(sim, previous, rng) if rng.random() < mistake_rate else None
            if slip is not None:
                n_mistakes += 1
                result = sim.step(slip)
                steps.append(ExpertStep(views, Decision(slip, MISTAKE_THOUGHT), result, mistake=True))
                continue
        decision = sim.expert()
        satisfied = sim.goal_satisfied()
        result = sim.step(decision.action)
        steps.append(ExpertStep(views, decision, result))
        if result.done:
            success = satisfied
            break
    return ExpertEpisode(instance, tuple(steps), success, perturb_rate, mistake_rate)


MISTAKE_THOUGHT = "(A deliberate mistake of a recovery demonstration: not the expert's choice.)"


def mistake_action(sim: Simulation, previous: Action | None, rng: random.Random) -> Action | None:
    """A mistake a learnt policy typically makes in the current state, drawn with ``rng``.

    One kind is drawn among those possible here: ``unseen`` (navigate to a receptacle the task's
    objects may be in that the agent has not seen: the rules reject it), ``repeat`` (the previous
    action, if any, again, unless it was ``Observe()``: at the same place this is usually rejected),
    ``detour`` (navigate to another seen receptacle: accepted, but no progress) or ``reach`` (the
    task's manipulation where it cannot be done yet: ``Pick`` of a task object not here,
    ``Place`` into a goal receptacle the agent is not at, ``Toggle`` of a target not here; only those
    the rules reject). ``TaskCompleted()`` is never a mistake (it would end the episode).

    Returns:
        The action, or ``None`` when no kind applies.
    """
    b, task = sim.belief, sim.task
    plausible = {r for a in task.atoms for r in ranked_receptacles(a.target, sim.scene.types)}
    kinds: dict[str, list[Action]] = {
        "unseen": [Action("Navigate", r) for r in sorted(plausible - set(b.seen) - set(b.assumed))],
        "repeat": [previous] if previous is not None and previous.verb not in ("Observe", "TaskCompleted") else [],
        "detour": [Action("Navigate", r) for r in sorted(b.seen) if r != b.place],
        "reach": _premature_manipulations(sim),
    }
    options = [k for k in ("unseen", "repeat", "detour", "reach") if kinds[k]]
    if not options:
        return None
    return rng.choice(kinds[rng.choice(options)])


def _premature_manipulations(sim: Simulation) -> list[Action]:
    """The task's unfinished manipulations that the rules reject in the current state (``reach`` mistakes)."""
    state, types = sim.state, sim.scene.types
    wanted: list[Action] = []
    for atom in sim.task.atoms:
        if atom.holds(state):
            continue
        if atom.kind in ("hold", "in") and state.held != atom.target:
            wanted.append(Action("Pick", atom.target))
        if atom.kind == "in" and atom.receptacle is not None and state.held == atom.target:
            wanted.append(Action("Place", atom.receptacle))
        if atom.kind in ("on", "off") and types.is_toggleable(atom.target):
            wanted.append(Action("Toggle", atom.target))
    return sorted({a for a in wanted if not check_action(sim.scene, state, a).executed}, key=lambda a: a.text)


def make_instance(seed: int, category: str) -> Instance:
    """The task of ``(seed, category)`` in its room (cached; see :func:`_make_instance`).

    Raises:
        SimError: unknown category, negative seed, or no acceptable sample (a simulator bug).
    """
    if category not in STEP_LIMITS:
        raise SimError(f"unknown category {category!r}; expected one of {', '.join(STEP_LIMITS)}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise SimError(f"a task seed must be an int >= 0, got {seed!r}")
    return _make_instance(seed, category)


@functools.lru_cache(maxsize=4096)
def _make_instance(seed: int, category: str) -> Instance:
    """The task of ``(seed, category)`` in its room.

    Draws :func:`~svll.sim.scenes.sample_instance` until the unperturbed expert solves it within the
    category's step limit less :data:`LENGTH_MARGIN` (room left for perturbations).

    Args:
        seed: the task seed (any int >= 0).
        category: one of :data:`~svll.sim.tasks.CATEGORIES`.

    Returns:
        The instance.

    Raises:
        SimError: no acceptable sample (a simulator bug).
    """
    budget = STEP_LIMITS[category] - LENGTH_MARGIN
    for attempt in range(MAX_ATTEMPTS):
        instance = sample_instance(seed, category, attempt)
        episode = run_expert(instance, max_steps=budget)
        if episode.success:
            return instance
    raise SimError(f"no solvable instance for seed {seed}, category {category} in {MAX_ATTEMPTS} attempts")
