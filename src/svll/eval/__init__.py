"""Evaluation: offline next-action accuracy, and closed-loop episodes scored by the five metrics.

- :mod:`svll.eval.violations`: the four typed violations (pure functions of an oracle and an action).
- :mod:`svll.eval.metrics`: SR, SPL, VAR, LR, CVR and Embodied-Reasoner's success (its own metric where an episode carries it), with 95% intervals.
- :mod:`svll.eval.policies`: spec strings (``hf:PATH``, ``openai:MODEL``, ``expert``, ``random``,
  ``file.py:function``) to policies.
- :mod:`svll.eval.evaluate`: :func:`evaluate`, one evaluation from an :class:`svll.config.EvalConfig`
  (``svll eval`` and the pipeline's rows).
- :mod:`svll.eval.runner`: the closed-loop runner (batched: one policy call per step across live episodes).
- :mod:`svll.eval.results` and :mod:`svll.eval.report`: the results JSON and the Table-1 style report.

Names are loaded lazily, so ``svll.eval.violations`` and ``svll.eval.metrics`` import without torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from svll.lazy import lazy_exports

if TYPE_CHECKING:
    from svll.eval.evaluate import evaluate
    from svll.eval.offline import ActionPredictions, predict_actions
    from svll.eval.runner import run_episodes
    from svll.eval.violations import classify_violation

_LAZY = {
    "evaluate": "svll.eval.evaluate",
    "ActionPredictions": "svll.eval.offline",
    "predict_actions": "svll.eval.offline",
    "classify_violation": "svll.eval.violations",
    "run_episodes": "svll.eval.runner",
}

__all__ = ["ActionPredictions", "classify_violation", "evaluate", "predict_actions", "run_episodes"]


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, globals(), __all__)
