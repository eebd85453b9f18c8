"""The built-in household simulator: world, rules, tasks, expert, renderer, data generator.

Pure Python plus PIL: importing it never imports torch or transformers, so the simulator runs
anywhere. The pieces, lowest first:

- :mod:`~svll.sim.catalogue`: receptacle, object and fixture types (AI2-THOR flags).
- :mod:`~svll.sim.world`: a :class:`Scene` (the fixed room) and a :class:`SimState` (what changes).
- :mod:`~svll.sim.views`: what a frame shows, as data; :mod:`~svll.sim.render` draws it.
- :mod:`~svll.sim.rules`: preconditions and effects of each action.
- :mod:`~svll.sim.tasks` and :mod:`~svll.sim.scenes`: tasks by category and the seeded rooms around them.
- :mod:`~svll.sim.expert`: the expert, which plans from what the agent has seen.
- :mod:`~svll.sim.episode`: :class:`Simulation`, one running episode with perturbations.
- :mod:`~svll.sim.splits` and :mod:`~svll.sim.generate`: seed splits, training data, contact sheets.

:class:`svll.envs.sim.SimEnv` puts it behind the :class:`~svll.envs.base.Env` protocol.
"""

from __future__ import annotations

from svll.sim.catalogue import FIXTURES, OBJECTS, RECEPTACLES, SIM_TYPES
from svll.sim.episode import (
    MAX_PERTURBATIONS,
    ExpertEpisode,
    ExpertStep,
    Simulation,
    StepResult,
    make_instance,
    run_expert,
)
from svll.sim.expert import Belief, Decision, decide, plan
from svll.sim.generate import (
    GenerationReport,
    category_for_seed,
    contact_sheet,
    episode_record,
    generate_dataset,
    task_line,
)
from svll.sim.render import encode_png, render_view, render_views
from svll.sim.rules import Outcome, apply_action, check_action
from svll.sim.scenes import Instance, sample_instance
from svll.sim.splits import SPLIT_SIZE, SPLITS, split_seeds
from svll.sim.tasks import CATEGORIES, STEP_LIMITS, SUBTYPES, Atom, Task
from svll.sim.views import ItemView, ReceptacleView, View, current_views
from svll.sim.world import Scene, SimError, SimState

__all__ = [
    "CATEGORIES",
    "FIXTURES",
    "MAX_PERTURBATIONS",
    "OBJECTS",
    "RECEPTACLES",
    "SIM_TYPES",
    "SPLITS",
    "SPLIT_SIZE",
    "STEP_LIMITS",
    "SUBTYPES",
    "Atom",
    "Belief",
    "Decision",
    "ExpertEpisode",
    "ExpertStep",
    "GenerationReport",
    "Instance",
    "ItemView",
    "Outcome",
    "ReceptacleView",
    "Scene",
    "SimError",
    "SimState",
    "Simulation",
    "StepResult",
    "Task",
    "View",
    "apply_action",
    "category_for_seed",
    "check_action",
    "contact_sheet",
    "current_views",
    "decide",
    "encode_png",
    "episode_record",
    "generate_dataset",
    "make_instance",
    "plan",
    "render_view",
    "render_views",
    "run_expert",
    "sample_instance",
    "split_seeds",
    "task_line",
]
