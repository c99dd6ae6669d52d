"""The per-stage config dataclasses nested into the Scenario (each lives beside its stage's code)."""

from lapclip.systems.localizer.config import LocalizerConfig
from lapclip.systems.logger.config import LoggingConfig
from lapclip.systems.operator.config import OperatorConfig
from lapclip.systems.rcm.config import ControllerConfig, PlannerConfig
from lapclip.systems.segmenter.config import SegmenterConfig

__all__ = ["ControllerConfig", "LocalizerConfig", "LoggingConfig", "OperatorConfig", "PlannerConfig",
           "SegmenterConfig"]
