"""Scenarios: one dataclass tree that configures the whole diagram, loaded with Drake's yaml_load_typed.

``LoadScenario(filename=..., scenario_name=..., data=...)`` reads a named scenario from a YAML file
(default: models/scenarios.yaml, which holds ``Sim``, ``Hardware`` and test scenarios built from YAML
anchors) and then layers an inline YAML override string on top, as the MIT manipulation station does.

Each stage keeps its own config dataclass beside its code (``lapclip.systems.<stage>.config``); this
module nests them. Poses are given as position (m) and roll-pitch-yaw (degrees, as people write them in
YAML) and converted to RigidTransforms by the helpers below. All other values are SI.
"""


import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.math import RigidTransform, RollPitchYaw

from lapclip.diagrams.stage_configs import (
    ControllerConfig,
    LocalizerConfig,
    LoggingConfig,
    OperatorConfig,
    PlannerConfig,
    SegmenterConfig,
)
from lapclip.models.robot import Q_HOME
from lapclip.systems.pointcloud.config import CameraConfig, PreprocessConfig

SCENARIOS_FILE = Path(__file__).resolve().parent.parent / "models" / "scenarios.yaml"


class ScenarioError(ValueError):
    """A scenario that cannot be loaded (unknown name, bad YAML, wrong field)."""


@dataclass
class RobotConfig:
    """The Panda and its simulated joint-impedance stand-in."""

    # Initial joint positions, rad (default: shaft through the Sim trocar, tip 5 cm inside).
    q_home: list[float] = field(default_factory=lambda: [float(v) for v in Q_HOME])
    # Gains of the InverseDynamicsController that stands in for the robot's own joint controller.
    kp: float = 100.0
    ki: float = 1.0
    kd: float = 20.0


@dataclass
class TrocarConfig:
    """The trocar: its remote centre of motion R in W. R's +z points along the insertion direction."""

    # p_WR, m.
    position: list[float] = field(default_factory=lambda: [0.64, 0.0, 0.24])
    # Orientation of R in W as roll, pitch, yaw in degrees (roll 180: +z points down; pitch 12.7: tilted
    # towards the phantom's target area, so the nominal insertion direction points at it).
    rpy_deg: list[float] = field(default_factory=lambda: [180.0, 12.7, 0.0])


@dataclass
class PhantomConfig:
    """Which phantom lies on the bench, and where (frame P in W)."""

    # "phantom" (5 mm silicone-tube vessels) or "synthetic" (randomized anatomy) for procedural ones.
    kind: str = "phantom"
    # Seed of the procedural phantom builder.
    seed: int = 0
    # A user phantom directory (phantom.json + meshes); empty: build one procedurally from the seed.
    directory: str = ""
    # p_WP, m.
    position: list[float] = field(default_factory=lambda: [0.55, 0.0, 0.0])
    # Orientation of P in W, roll-pitch-yaw in degrees.
    rpy_deg: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


@dataclass
class HardwareConfig:
    """The LCM interface of the real Panda (drake-franka-driver's contract)."""

    # LCM URL; memq:// keeps traffic inside the process (tests).
    lcm_url: str = "memq://"
    # Channels of drake-franka-driver.
    status_channel: str = "PANDA_STATUS"
    command_channel: str = "PANDA_COMMAND"
    # A status older than this (wall clock) is stale: commands are held, s.
    status_timeout_s: float = 0.1
    # The camera: "folder" (the newest file of cloud_dir) or "zivid" (a Zivid camera through the zivid
    # package, captured on request; zivid_settings: a settings .yml, zivid_serial: which camera).
    camera: str = "folder"
    zivid_settings: str = ""
    zivid_serial: str = ""
    # Without a camera driver: a folder where the camera's tool exports captures (PLY/PCD, camera
    # frame, metres); the newest file is the station's camera.point_cloud. The camera pose is
    # scenario.camera's (a calibrated X_WC).
    cloud_dir: str = ""


@dataclass
class Scenario:
    """Everything that configures one run of lapclip."""

    # Seed of every random choice not seeded elsewhere.
    random_seed: int = 0
    # Which station the diagram gets: "sim" (the simulated bench; `lapclip simulate`) or "hardware"
    # (the real arm over LCM; `lapclip run`). The two export the same ports.
    station: str = "sim"
    # Upper bound on simulated time, s.
    simulation_duration: float = 600.0
    # Discrete time step of the MultibodyPlant, s (1 ms: the Panda's control rate).
    time_step: float = 0.001
    # Robot, trocar and phantom placement.
    robot: RobotConfig = field(default_factory=RobotConfig)
    trocar: TrocarConfig = field(default_factory=TrocarConfig)
    phantom: PhantomConfig = field(default_factory=PhantomConfig)
    # The stages, in diagram order.
    camera: CameraConfig = field(default_factory=CameraConfig)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    segmenter: SegmenterConfig = field(default_factory=SegmenterConfig)
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    hardware: HardwareConfig = field(default_factory=HardwareConfig)


def LoadScenario(*, filename: str | Path | None = None, scenario_name: str | None = None,
                 data: str | None = None) -> Scenario:
    """Loads a scenario: the named entry of ``filename`` (default models/scenarios.yaml), then ``data``.

    Args:
        filename: a YAML file of named scenarios; None uses the shipped models/scenarios.yaml when a
            scenario_name is given, else starts from the dataclass defaults.
        scenario_name: the top-level key to read (e.g. "Sim"); None reads the whole file as one scenario.
        data: an inline YAML string layered on top (e.g. "{phantom: {seed: 3}}").

    Raises:
        ScenarioError: with one line saying what is wrong.
    """
    result = Scenario()
    if filename is None and scenario_name is not None:
        filename = SCENARIOS_FILE
    if filename is not None:
        path = Path(filename)
        if not path.is_file():
            raise ScenarioError(f"scenario file not found: {path}")
        if scenario_name is not None:
            names = ScenarioNames(path)
            if scenario_name not in names:
                raise ScenarioError(f"unknown scenario '{scenario_name}' in {path.name}; "
                                    f"choose one of: {', '.join(names)}")
        _precheck_yaml(path.read_text(), path.name, scenario_name)
        try:
            result = yaml_load_typed(schema=Scenario, filename=str(path), child_name=scenario_name,
                                     defaults=result, retain_map_defaults=True)
        except Exception as e:  # Drake raises RuntimeError with a multi-line message.
            raise ScenarioError(f"bad scenario {scenario_name or ''} in {path.name}: {_first_line(e)}")
    if data:
        _precheck_yaml(data, "--set", None, prefix="bad scenario override: ")
        try:
            result = yaml_load_typed(schema=Scenario, data=data, defaults=result,
                                     retain_map_defaults=True)
        except Exception as e:
            raise ScenarioError(f"bad scenario override: {_first_line(e)}")
    _validate(result)
    return result


def ScenarioNames(filename: str | Path = SCENARIOS_FILE) -> list[str]:
    """The named scenarios of a scenarios file, in file order."""
    import yaml

    try:
        doc = yaml.safe_load(Path(filename).read_text())
    except yaml.YAMLError as e:
        raise ScenarioError(_yaml_error(e, Path(filename).name)) from None
    if not isinstance(doc, dict):
        raise ScenarioError(f"{Path(filename).name} holds no named scenarios")
    return [k for k in doc if not str(k).startswith("_")]


def DumpScenario(scenario: Scenario) -> str:
    """The fully resolved scenario as YAML (for `lapclip scenario --print` and the logs)."""
    return yaml_dump_typed(scenario)


def _yaml_error(e, where: str) -> str:
    """One line for a YAML syntax error, with its line and column."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or _first_line(e)
    at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return f"bad YAML in {where}{at}: {problem}"


def _type_name(tp) -> str:
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(tp, str(tp))


def _check_fields(schema, node, path: str) -> None:
    """Walk YAML data against the dataclass schema; a scalar of the wrong type names its field."""
    import typing

    if not dataclasses.is_dataclass(schema) or not isinstance(node, dict):
        return
    hints = typing.get_type_hints(schema)
    for key, value in node.items():
        if key not in hints or str(key).startswith("<<"):
            continue
        tp = hints[key]
        name = f"{path}{key}"
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
            inner = [a for a in args if a is not type(None)]
            if value is None or len(inner) != 1:
                continue
            tp, origin, args = inner[0], typing.get_origin(inner[0]), typing.get_args(inner[0])
        if tp in (float, int, bool, str):
            ok = (isinstance(value, bool) if tp is bool else
                  isinstance(value, str) if tp is str else
                  isinstance(value, int) and not isinstance(value, bool) if tp is int else
                  isinstance(value, (int, float)) and not isinstance(value, bool))
            if not ok:
                raise ScenarioError(f"field '{name}': expected {_type_name(tp)}, got {value!r}")
        elif origin is list and isinstance(value, list) and args and args[0] in (float, int):
            for v in value:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or (args[0] is int and isinstance(v, float)):
                    raise ScenarioError(f"field '{name}': expected a list of {_type_name(args[0])}s, got {value!r}")
        elif origin is list and isinstance(value, list) and args and dataclasses.is_dataclass(args[0]):
            for i, v in enumerate(value):
                _check_fields(args[0], v, f"{name}[{i}].")
        elif dataclasses.is_dataclass(tp):
            _check_fields(tp, value, f"{name}.")


def _precheck_yaml(text: str, where: str, child: str | None, prefix: str = "") -> None:
    """YAML syntax (with position) and field types (with the field's name) before Drake's loader."""
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ScenarioError(prefix + _yaml_error(e, where)) from None
    if child is not None:
        doc = doc.get(child) if isinstance(doc, dict) else None
    try:
        _check_fields(Scenario, doc, "")
    except ScenarioError as e:
        raise ScenarioError(f"{prefix}{'' if prefix else f'bad scenario {child or chr(32)} in {where}: '}{e}") from None


def _first_line(e: Exception) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _validate(s: Scenario) -> None:
    def vec(name, value, n):
        if len(value) != n or not all(math.isfinite(v) for v in value):
            raise ScenarioError(f"{name} needs {n} finite numbers, got {value}")

    vec("robot.q_home", s.robot.q_home, 7)
    vec("trocar.position", s.trocar.position, 3)
    vec("trocar.rpy_deg", s.trocar.rpy_deg, 3)
    vec("phantom.position", s.phantom.position, 3)
    vec("phantom.rpy_deg", s.phantom.rpy_deg, 3)
    vec("camera.calibration_error.position_m", s.camera.calibration_error.position_m, 3)
    vec("camera.calibration_error.rpy_deg", s.camera.calibration_error.rpy_deg, 3)
    if s.time_step <= 0:
        raise ScenarioError(f"time_step must be positive, got {s.time_step}")
    if not (math.isfinite(s.simulation_duration) and s.simulation_duration > 0):
        raise ScenarioError(f"simulation_duration must be a positive number of seconds, got {s.simulation_duration}")
    if s.station not in ("sim", "hardware"):
        raise ScenarioError(f"station must be 'sim' or 'hardware', got '{s.station}'")
    if s.phantom.kind not in ("phantom", "synthetic"):
        raise ScenarioError(f"phantom.kind must be 'phantom' or 'synthetic', got '{s.phantom.kind}'")


def PoseFromConfig(position, rpy_deg) -> RigidTransform:
    """RigidTransform from a position (m) and roll-pitch-yaw (deg)."""
    return RigidTransform(RollPitchYaw(np.radians(np.asarray(rpy_deg, float))),
                          np.asarray(position, float))


def X_WR(scenario: Scenario) -> RigidTransform:
    """Pose of the RCM frame R in W."""
    return PoseFromConfig(scenario.trocar.position, scenario.trocar.rpy_deg)


def X_WP(scenario: Scenario) -> RigidTransform:
    """Pose of the phantom frame P in W."""
    return PoseFromConfig(scenario.phantom.position, scenario.phantom.rpy_deg)


def replace(obj, **changes):
    """dataclasses.replace, re-exported for scenario tweaks in scripts and tests."""
    return dataclasses.replace(obj, **changes)
