"""Every config schema of svll, one per setting, and their reading.

- :mod:`svll.config.overrides`: YAML files, dotted ``key=value`` overrides, merges, error text.
- :mod:`svll.config.stages`: the three training stages (``python -m svll.train``).
- :mod:`svll.config.eval`: :class:`EvalConfig`, one evaluation (``svll eval``, the pipeline's rows).
- :mod:`svll.config.prefs`: :class:`PrefsConfig`, preference rollouts (``svll prefs build``, ``prefs:``).
- :mod:`svll.config.pipeline`: :class:`PipelineConfig`, the recipe end to end, composing the others.

Names load on first access, so importing :mod:`svll.config.eval` (torch-free) does not import the stage
schemas (which read :mod:`svll.losses`' defaults, and so torch).
"""

from __future__ import annotations

from svll.lazy import lazy_exports

_LAZY: dict[str, str] = {
    "BiasDPOSection": "svll.config.stages",
    "CONFIG_FILENAME": "svll.config.stages",
    "DEFAULT_PROTOCOL": "svll.config.eval",
    "DataSection": "svll.config.stages",
    "EVAL_PROTOCOLS": "svll.config.eval",
    "EvalConfig": "svll.config.eval",
    "EvalLoopConfig": "svll.config.eval",
    "EvalProtocol": "svll.config.eval",
    "FreezeSection": "svll.config.stages",
    "LoraSection": "svll.config.stages",
    "ModelSection": "svll.config.stages",
    "PipelineConfig": "svll.config.pipeline",
    "PrefsConfig": "svll.config.prefs",
    "PromptSection": "svll.config.stages",
    "SFTStageConfig": "svll.config.stages",
    "SFTTrainSection": "svll.config.stages",
    "STAGE_CONFIGS": "svll.config.stages",
    "Section": "svll.config.overrides",
    "Stage1Config": "svll.config.stages",
    "Stage2Config": "svll.config.stages",
    "Stage3Config": "svll.config.stages",
    "Stage3Data": "svll.config.stages",
    "Stage3Prompt": "svll.config.stages",
    "Stage3TrainSection": "svll.config.stages",
    "StageConfig": "svll.config.stages",
    "TrainSection": "svll.config.stages",
    "apply_overrides": "svll.config.overrides",
    "expand_dotted": "svll.config.overrides",
    "format_errors": "svll.config.overrides",
    "has_dotted": "svll.config.overrides",
    "load_config": "svll.config.stages",
    "load_saved_config": "svll.config.stages",
    "merge": "svll.config.overrides",
    "parse_override": "svll.config.overrides",
    "read_pipeline_config": "svll.config.pipeline",
    "read_yaml": "svll.config.overrides",
    "save_config": "svll.config.stages",
    "set_dotted": "svll.config.overrides",
    "validate": "svll.config.overrides",
}

__all__ = [
    "CONFIG_FILENAME",
    "DEFAULT_PROTOCOL",
    "EVAL_PROTOCOLS",
    "STAGE_CONFIGS",
    "BiasDPOSection",
    "DataSection",
    "EvalConfig",
    "EvalLoopConfig",
    "EvalProtocol",
    "FreezeSection",
    "LoraSection",
    "ModelSection",
    "PipelineConfig",
    "PrefsConfig",
    "PromptSection",
    "SFTStageConfig",
    "SFTTrainSection",
    "Section",
    "Stage1Config",
    "Stage2Config",
    "Stage3Config",
    "Stage3Data",
    "Stage3Prompt",
    "Stage3TrainSection",
    "StageConfig",
    "TrainSection",
    "apply_overrides",
    "expand_dotted",
    "format_errors",
    "has_dotted",
    "load_config",
    "load_saved_config",
    "merge",
    "parse_override",
    "read_pipeline_config",
    "read_yaml",
    "save_config",
    "set_dotted",
    "validate",
]


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, globals(), __all__)
