"""Configuration of the MCAP logger (nested by the scenario as ``Scenario.logging``)."""

from dataclasses import dataclass


@dataclass
class LoggingConfig:
    """What the McapLogger writes, and how often. Path-independent: the output path is given by the caller.

    Loadable with ``pydrake.common.yaml.yaml_load_typed(schema=LoggingConfig, data=...)``.
    """

    # Write a log at all (False: the diagram builds no logger).
    enabled: bool = True
    # Rate of /panda/joint_states, /panda/command and the robot's /tf, in Hz of simulation time.
    joint_rate_hz: float = 50.0
    # Rate at which the event-like inputs (clouds, segmentations, localizations, plans, statuses,
    # operator events, placed clips) are polled; each is written only when it changed. Hz of simulation time.
    poll_rate_hz: float = 20.0
    # Write /camera/points (one message per capture_id).
    log_clouds: bool = True
    # Write /perception/segmentation (one message per segmented capture_id).
    log_segmentations: bool = True
    # MCAP chunk size in bytes; a chunk is written and the file flushed whenever one fills up.
    chunk_size_bytes: int = 262144
    # Also close the open chunk and flush the file when this much wall-clock time (s) has passed since
    # the last flush, so a run killed in a quiet phase loses at most this much. <= 0 disables it.
    flush_interval_s: float = 1.0
    # Chunk compression: "zstd", "lz4" or "none".
    compression: str = "zstd"
    # Points per spline polyline in /perception/scene.
    spline_samples: int = 100
