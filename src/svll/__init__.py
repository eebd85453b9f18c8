"""svll: Staged Vision-Language Learning for embodied task planners.

The top level stays torch-free: ``svll.actions``, the data records and the simulator import without
torch. The loss (``BiasDPOLoss``, ``bias_dpo_loss``, ``BiasDPOOutput``) is loaded lazily on first
access, so ``from svll import BiasDPOLoss`` works as usual and imports torch only then.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from svll.actions import Action, parse_action, parse_action_lenient
from svll.errors import ActionParseError, ConfigError, DataError, ModelLoadError, SvllError
from svll.lazy import lazy_exports

if TYPE_CHECKING:
    from svll.losses import BiasDPOLoss, BiasDPOOutput, bias_dpo_loss

__version__ = "0.1.0"

_LAZY = {"BiasDPOLoss": "svll.losses", "BiasDPOOutput": "svll.losses", "bias_dpo_loss": "svll.losses"}

__all__ = [
    "Action",
    "ActionParseError",
    "BiasDPOLoss",
    "BiasDPOOutput",
    "ConfigError",
    "DataError",
    "ModelLoadError",
    "SvllError",
    "__version__",
    "bias_dpo_loss",
    "parse_action",
    "parse_action_lenient",
]


__getattr__, __dir__ = lazy_exports(__name__, _LAZY, globals(), __all__)
