"""The SVLL recipe end to end, resumable (``svll pipeline``).

- :mod:`svll.pipeline.steps`: the step engine (run layout, fingerprints, markers, resume, the DAG).
- :mod:`svll.pipeline.jobs`, :mod:`svll.pipeline.worker`: steps side by side in worker processes (``jobs``).
- :mod:`svll.pipeline.recipe`: the SVLL steps (data, base, the stages, preferences, evaluation rows) and
  :func:`run_pipeline`.
- :mod:`svll.pipeline.report`: ``report.md`` and its charts.
- The config: :mod:`svll.config.pipeline` (:class:`PipelineConfig`, re-exported here).

Names are loaded on first access, so a worker process (which imports :mod:`svll.pipeline.worker`) pays
for torch only when its steps need it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from svll.lazy import lazy_exports

if TYPE_CHECKING:
    from svll.config.pipeline import ROWS, PipelineConfig, Row
    from svll.pipeline.recipe import (
        STEPS,
        Pipeline,
        config_warnings,
        load_pipeline_config,
        mistake_history,
        prefs_history,
        resolve_stage_configs,
        run_pipeline,
    )
    from svll.pipeline.report import findings, write_pipeline_report
    from svll.pipeline.steps import (
        LATER_DEFAULTS,
        PipelineResult,
        PipelineStep,
        RunLayout,
        StepError,
        StepOutcome,
        fingerprint,
    )

_LAZY: dict[str, str] = {
    **dict.fromkeys(("ROWS", "PipelineConfig", "Row"), "svll.config.pipeline"),
    **dict.fromkeys(("STEPS", "Pipeline", "config_warnings", "load_pipeline_config", "mistake_history",
                     "prefs_history", "resolve_stage_configs", "run_pipeline"), "svll.pipeline.recipe"),
    **dict.fromkeys(("findings", "write_pipeline_report"), "svll.pipeline.report"),
    **dict.fromkeys(("LATER_DEFAULTS", "PipelineResult", "PipelineStep", "RunLayout", "StepError", "StepOutcome",
                     "fingerprint"), "svll.pipeline.steps"),
}

__all__ = [
    "LATER_DEFAULTS",
    "Pipeline",
    "PipelineConfig",
    "PipelineResult",
    "PipelineStep",
    "ROWS",
    "Row",
    "RunLayout",
    "STEPS",
    "StepError",
    "StepOutcome",
    "config_warnings",
    "findings",
    "fingerprint",
    "load_pipeline_config",
    "mistake_history",
    "prefs_history",
    "resolve_stage_configs",
    "run_pipeline",
    "write_pipeline_report",
]


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, globals(), __all__)
