"""The channels of a lapclip MCAP log: topic names, frame names, log times and JSON values.

The table of channels, their schemas and what each carries is lapclip.systems.logger.mcap_log's docstring
(docs/architecture.md "Logs"). Times are simulation seconds, stored as integer nanoseconds.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

PANDA_JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
WORLD_FRAME = "world"
CAMERA_FRAME = "camera"

TOPIC_POINTS = "/camera/points"
TOPIC_CAPTURE = "/camera/capture"
TOPIC_SEGMENTATION = "/perception/segmentation"
TOPIC_SEGMENTATION_INFO = "/perception/segmentation_info"
TOPIC_LOCALIZATION = "/perception/localization"
TOPIC_SCENE = "/perception/scene"
TOPIC_PLAN = "/plan"
TOPIC_TF = "/tf"
TOPIC_JOINT_STATES = "/panda/joint_states"
TOPIC_COMMAND = "/panda/command"
TOPIC_EVENTS = "/operator/events"
TOPIC_STATUS_PREFIX = "/status/"
TOPIC_SCENARIO = "/scenario"


def seconds_to_ns(t_s: float) -> int:
    """Simulation time (s) -> integer nanoseconds (>= 0) as MCAP stores it."""
    if not math.isfinite(t_s) or t_s < 0:
        raise ValueError(f"log time must be a finite, non-negative number of seconds, got {t_s}")
    return int(round(t_s * 1e9))


def _jsonable(obj: Any) -> Any:
    """Convert numpy values, RigidTransforms, tuples and dataclass-like objects into JSON types."""
    from pydrake.math import RigidTransform

    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        v = float(obj)
        return v if math.isfinite(v) else None  # JSON has no NaN: missing values are null
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, RigidTransform):
        return _jsonable(obj.GetAsMatrix4())
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    if hasattr(obj, "__dataclass_fields__"):
        return {k: _jsonable(getattr(obj, k)) for k in obj.__dataclass_fields__}
    return str(obj)
