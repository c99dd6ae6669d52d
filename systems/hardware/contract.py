"""drake-franka-driver's LCM contract, the one both ends of the wire agree on.

The diagram's hardware station (``lapclip.diagrams.hardware``, configured by the scenario's
``hardware.contract``) and the robot-side driver (``franka_driver.DriverConfig.contract``, ``lapclip driver
franka``) each hold one ``LcmContract``; docs/architecture.md ("The hardware path") and
docs/reference/hardware.md describe the messages. Plain dataclass, loadable by
``pydrake.common.yaml.yaml_load_typed`` (so its annotations stay real types: no ``from __future__ import
annotations`` here); SI units.
"""

import math
from dataclasses import dataclass

# drake-franka-driver's control mode bits (lcmt_panda_status.CONTROL_MODE_*); lapclip speaks position only.
CONTROL_MODES = {"position": 1}
CONTROL_MODE_POSITION = CONTROL_MODES["position"]
# The robots whose joint range the driver knows (franka_commands.joint_range).
ROBOT_MODELS = ("panda", "fr3")
MAX_COMMAND_EXPIRY_S = 1.0


@dataclass
class LcmContract:
    """What the hardware station and the robot-side driver agree on (module docstring)."""

    # The channel of lcmt_panda_status: the driver publishes it, the station decodes it.
    status_channel: str = "PANDA_STATUS"
    # The channel of lcmt_panda_command: the station publishes it, the driver obeys it.
    command_channel: str = "PANDA_COMMAND"
    # The driver's own counters beside PANDA_STATUS (JSON, 10 Hz: commands accepted, refusals by reason,
    # whether a key is required), which lcmt_panda_status has no field for.
    driver_status_channel: str = "PANDA_DRIVER_STATUS"
    # drake-franka-driver's control mode: "position" (joint position commands, tracked by the robot's
    # own joint controller), the only one lapclip speaks.
    control_mode: str = "position"
    # Which robot's joint range the driver checks commands against: "panda", or "fr3" (an FR3, and
    # franka-sim, which serves one).
    model: str = "panda"
    # The station: a PANDA_STATUS older than this (wall clock, since its arrival) is stale and the
    # command is held, s.
    status_timeout_s: float = 0.1
    # The driver: a PANDA_COMMAND whose utime is further than this from its wall clock is dropped
    # (drake-franka-driver's --expire_sec), s.
    command_expiry_s: float = 0.1
    # One PANDA_COMMAND per this much diagram time: the station's publish period, and the period at
    # which the driver replays the stream (CommandPlayer), s.
    command_period_s: float = 0.001
    # The key both ends share (a file of at least 32 bytes, mode 600, e.g. `openssl rand -hex 32`): the
    # station tags every PANDA_COMMAND with an HMAC of it and the driver obeys only commands with a valid
    # tag (command_auth.py). Required when the bus can leave the host (udpm ttl > 0); "" on a host-only
    # bus: no tag, and any local process can command the arm. `~` is expanded.
    key_file: str = ""

    @property
    def control_mode_bit(self) -> int:
        """The control mode as lcmt_panda_command.control_mode_expected numbers it."""
        return CONTROL_MODES[self.control_mode]

    def validate(self) -> None:
        """Raises ValueError, naming the field first, for a contract neither end can keep."""
        for name in ("status_channel", "command_channel", "driver_status_channel"):
            if not getattr(self, name):
                raise ValueError(f"{name} must name an LCM channel, got ''")
        channels = [self.status_channel, self.command_channel, self.driver_status_channel]
        if len(set(channels)) < 3:
            raise ValueError("command_channel must differ from status_channel and driver_status_channel, got "
                             f"{' / '.join(channels)}")
        if self.control_mode not in CONTROL_MODES:
            raise ValueError(f"control_mode must be one of {', '.join(CONTROL_MODES)}, got '{self.control_mode}'")
        if self.model not in ROBOT_MODELS:
            raise ValueError(f"model must be one of {', '.join(ROBOT_MODELS)}, got '{self.model}'")
        for name in ("status_timeout_s", "command_expiry_s", "command_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {value}")
        # A command older than this still moves the arm: beyond a second, a delayed or replayed stream could.
        if self.command_expiry_s > MAX_COMMAND_EXPIRY_S:
            raise ValueError(f"command_expiry_s must be at most {MAX_COMMAND_EXPIRY_S:g} s, got "
                             f"{self.command_expiry_s:g}")
        if self.command_period_s >= self.command_expiry_s:
            raise ValueError(f"command_period_s ({self.command_period_s:g}) must be shorter than command_expiry_s "
                             f"({self.command_expiry_s:g})")
