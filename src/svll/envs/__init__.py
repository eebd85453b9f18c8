"""Environments behind one protocol: the built-in simulator and AI2-THOR.

``SimEnv``, ``sim_task`` and ``read_sim_tasks`` (:mod:`svll.envs.sim`) and ``ThorEnv``, ``SimThorEnv``
and ``read_er_tasks`` (:mod:`svll.envs.thor`) load on first access, so importing the protocol alone
does not build the simulator; none imports torch, and ``svll.envs.thor`` imports ai2thor only when a
controller starts.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from svll.envs.base import Env, EnvTask, Observation, Oracle, StepInfo
from svll.lazy import lazy_exports

if TYPE_CHECKING:
    from svll.envs.sim import SimEnv, read_sim_tasks, sim_task
    from svll.envs.sim_thor import SimThorEnv
    from svll.envs.thor import ThorEnv, read_er_tasks

_LAZY = {
    "SimEnv": "svll.envs.sim",
    "read_sim_tasks": "svll.envs.sim",
    "sim_task": "svll.envs.sim",
    "SimThorEnv": "svll.envs.sim_thor",
    "ThorEnv": "svll.envs.thor",
    "read_er_tasks": "svll.envs.thor",
}

__all__ = [
    "Env", "EnvTask", "Observation", "Oracle", "SimEnv", "SimThorEnv", "StepInfo", "ThorEnv",
    "read_er_tasks", "read_sim_tasks", "sim_task",
]


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, globals(), __all__)
