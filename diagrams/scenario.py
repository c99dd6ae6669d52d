"""Scenarios: one dataclass tree that configures the whole diagram, loaded with Drake's yaml_load_typed.

``LoadScenario(filename=..., scenario_name=..., data=...)`` reads a named scenario from a YAML file
(default: models/scenarios.yaml, which holds ``Sim``, ``Hardware`` and test scenarios built from YAML
anchors) and then layers an inline YAML override string on top, as Drake's hardware_sim and the MIT
manipulation station do. Where Drake has a config of its own the Scenario uses it (``SimulatorConfig``,
``MultibodyPlantConfig``, ``DrakeLcmParams``, ``VisualizationConfig``); each stage keeps its config
dataclass beside its code (``lapclip.systems.<stage>.config``) and this module nests them
(docs/architecture.md, "The diagram").

Errors are one line that names the field: a YAML syntax error its line and column, a value of the
wrong type or an unknown key its dotted field path (and, in a file, its line), which Drake's loader
knows but does not say (``_field_error``); a value out of range the field whose ``validate()`` refused it
(each config checks its own fields; ``Scenario.validate`` calls them all, and LoadScenario calls it).

Poses are given as position (m) and roll-pitch-yaw (degrees, as people write them in YAML) and converted
to RigidTransforms by the helpers below (the trocar's: ``X_WR``, its one home). All other values are SI.
"""

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.lcm import DrakeLcmParams
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.analysis import SimulatorConfig
from pydrake.visualization import VisualizationConfig

from lapclip.diagrams.stage_configs import (
    ControllerConfig,
    LocalizerConfig,
    LoggingConfig,
    OperatorConfig,
    PlannerConfig,
    SegmenterConfig,
)
from lapclip.models.robot import Q_HOME
from lapclip.systems.calibration.config import CalibrationConfig
from lapclip.systems.hardware.contract import LcmContract
from lapclip.systems.pointcloud.config import CameraConfig, PreprocessConfig

SCENARIOS_FILE = Path(__file__).resolve().parent.parent / "models" / "scenarios.yaml"
STATIONS = ("sim", "hardware")
PHANTOM_KINDS = ("phantom", "synthetic")
HARDWARE_CAMERAS = ("folder", "zivid")


class ScenarioError(ValueError):
    """A scenario that cannot be loaded (unknown name, bad YAML, wrong field)."""


def _finite_vector(name: str, value, n: int) -> None:
    if len(value) != n or not all(math.isfinite(v) for v in value):
        raise ValueError(f"{name} needs {n} finite numbers, got {value}")


@dataclass
class RobotConfig:
    """The Panda and the simulated stand-in for its joint position loop."""

    # Initial joint positions, rad (default: shaft through the default trocar, tip 5 cm inside).
    q_home: list[float] = field(default_factory=lambda: [float(v) for v in Q_HOME])
    # Gains of the inverse-dynamics PD that stands in for the robot's own joint position loop (1/s^2,
    # 1/s^3, 1/s: they are multiplied by the mass matrix; ki != 0 takes Drake's InverseDynamicsController).
    # Critically damped at 150 rad/s, with the command's acceleration fed forward: the arm follows the command
    # to a few microradians and stops when it stops.
    kp: float = 22500.0
    ki: float = 0.0
    kd: float = 300.0

    def validate(self) -> None:
        _finite_vector("q_home", self.q_home, 7)


@dataclass
class TrocarConfig:
    """The trocar: its remote centre of motion R in W. R's +z points along the insertion direction.
    The one home of the trocar pose: everything else takes it from ``X_WR``."""

    # p_WR, m.
    position: list[float] = field(default_factory=lambda: [0.64, 0.0, 0.24])
    # Orientation of R in W as roll, pitch, yaw in degrees (roll 180: +z points down; pitch 12.7: tilted
    # towards the phantom's target area, so the nominal insertion direction points at it).
    rpy_deg: list[float] = field(default_factory=lambda: [180.0, 12.7, 0.0])

    def validate(self) -> None:
        _finite_vector("position", self.position, 3)
        _finite_vector("rpy_deg", self.rpy_deg, 3)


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

    def validate(self) -> None:
        if self.kind not in PHANTOM_KINDS:
            raise ValueError(f"kind must be 'phantom' or 'synthetic', got '{self.kind}'")
        _finite_vector("position", self.position, 3)
        _finite_vector("rpy_deg", self.rpy_deg, 3)


@dataclass
class HardwareConfig:
    """The real Panda's interface: which LCM bus, drake-franka-driver's contract, the camera."""

    # Which of the scenario's lcm_buses carries PANDA_STATUS and PANDA_COMMAND.
    lcm_bus: str = "default"
    # drake-franka-driver's LCM contract (channels, control mode, robot model, status timeout, command
    # expiry and period), the same LcmContract the robot-side driver (`lapclip driver`) keeps.
    contract: LcmContract = field(default_factory=LcmContract)
    # The camera: "folder" (the newest file of cloud_dir) or "zivid" (a Zivid camera through the zivid
    # package, captured on request; zivid_settings: a settings .yml, zivid_serial: which camera).
    camera: str = "folder"
    zivid_settings: str = ""
    zivid_serial: str = ""
    # Without a camera driver: a folder where the camera's tool exports captures (PLY/PCD, camera
    # frame, metres); the newest file is the station's camera.point_cloud. The camera pose is
    # scenario.camera's (a calibrated X_WC).
    cloud_dir: str = ""

    def validate(self) -> None:
        try:
            self.contract.validate()
        except ValueError as e:
            raise ValueError(f"contract.{e}") from None
        if self.camera not in HARDWARE_CAMERAS:
            raise ValueError(f"camera must be 'folder' or 'zivid', got '{self.camera}'")


@dataclass
class Scenario:
    """Everything that configures one run of lapclip (fields in the order of Drake's hardware_sim)."""

    # Seed of every random choice not seeded elsewhere (the camera noise). Always deterministic in the
    # Scenario: a caller who wants randomness sets it from their own.
    random_seed: int = 0

    # The maximum simulated time, s: the run ends here if the procedure has not ended it before.
    simulation_duration: float = 600.0

    # Simulator configuration (integrator and publisher parameters), applied with ApplySimulatorConfig to
    # every Simulator of the scenario. target_realtime_rate 0 runs as fast as it can; 1 paces simulated
    # time to the wall clock (required by the hardware station: the robot moves in wall-clock time).
    simulator_config: SimulatorConfig = field(default_factory=SimulatorConfig)

    # Plant configuration (time step and contact parameters) of the simulated station's MultibodyPlant:
    # discrete, 1 ms, Drake's "lagged" contact approximation (contact is filtered out; see station.py); its
    # step a discrete update (no sampled output ports), simultaneous with the 1 kHz controller's.
    plant_config: MultibodyPlantConfig = field(default_factory=lambda: MultibodyPlantConfig(
        time_step=0.001, discrete_contact_approximation="lagged", use_sampled_output_ports=False))

    # A map of {bus_name: lcm_params} for the LCM transceivers of the hardware station (hardware.lcm_bus)
    # and the visualization (visualization.lcm_bus). "default" is memq://: in-process, nothing leaves it.
    lcm_buses: dict[str, DrakeLcmParams] = field(default_factory=lambda: {
        "default": DrakeLcmParams(lcm_url="memq://")})

    # Visualization configuration of the station's Meshcat drawing (ApplyVisualizationConfig, used when a
    # run draws in Meshcat: --meshcat, the operator's page, replay.html): illustration geometry only.
    visualization: VisualizationConfig = field(default_factory=lambda: VisualizationConfig(
        publish_proximity=False, publish_contacts=False, publish_inertia=False,
        enable_meshcat_creation=False))

    # Which station the diagram gets: "sim" (the simulated bench; `lapclip simulate`) or "hardware"
    # (the real arm over LCM; `lapclip run`). The two export the same ports.
    station: str = "sim"

    # The Panda: initial joint positions and the simulated joint controller's gains.
    robot: RobotConfig = field(default_factory=RobotConfig)

    # The trocar's remote centre of motion R in W (X_WR).
    trocar: TrocarConfig = field(default_factory=TrocarConfig)

    # Which phantom lies on the bench, and its pose P in W.
    phantom: PhantomConfig = field(default_factory=PhantomConfig)

    # The depth camera: intrinsics, pose, noise (and, in simulation, a calibration error).
    camera: CameraConfig = field(default_factory=CameraConfig)

    # Point-cloud preprocessing: crop, outlier removal, table plane, voxel grid.
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)

    # The segmenter: network weights, decoding, test-time views (or the ground-truth oracle).
    segmenter: SegmenterConfig = field(default_factory=SegmenterConfig)

    # The spline localizer and its clip targets.
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)

    # Who approves targets and plans (scripted, terminal, meshcat) and in which order the clips go.
    operator: OperatorConfig = field(default_factory=OperatorConfig)

    # The RCM clip motion planner.
    planner: PlannerConfig = field(default_factory=PlannerConfig)

    # The RCM controller (its own 1 kHz period_s, the control rate users tune).
    controller: ControllerConfig = field(default_factory=ControllerConfig)

    # The tool registration: the shaft seen in each capture corrects the targets (the camera's pose error),
    # and the last-millimetre check at the align waypoint corrects the insertion.
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)

    # The MCAP log: what is logged, at which rates, how it is chunked and compressed.
    logging: LoggingConfig = field(default_factory=LoggingConfig)

    # The real arm's interface: LCM bus, drake-franka-driver's contract, the camera.
    hardware: HardwareConfig = field(default_factory=HardwareConfig)

    def validate(self) -> None:
        """Checks every field; raises ScenarioError naming the first one out of range."""
        if not (math.isfinite(self.simulation_duration) and self.simulation_duration > 0):
            raise ScenarioError("simulation_duration must be a positive number of seconds, got "
                                f"{self.simulation_duration}")
        if self.station not in STATIONS:
            raise ScenarioError(f"station must be 'sim' or 'hardware', got '{self.station}'")
        self._validate_drake_configs()
        for name in ("hardware", "visualization"):
            bus = getattr(self, name).lcm_bus
            if bus not in self.lcm_buses:
                raise ScenarioError(f"{name}.lcm_bus '{bus}' is not one of lcm_buses ({', '.join(self.lcm_buses)})")
        if self.station == "hardware" and self.simulator_config.target_realtime_rate != 1.0:
            raise ScenarioError("simulator_config.target_realtime_rate must be 1.0 on the hardware station (the "
                                f"arm moves in wall-clock time), got {self.simulator_config.target_realtime_rate}")
        # Every nested config that checks itself (its messages name its own field first).
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if hasattr(value, "validate"):
                try:
                    value.validate()
                except ScenarioError:
                    raise
                except ValueError as e:
                    raise ScenarioError(f"{f.name}.{e}") from None
        # CameraConfig (systems/pointcloud/config.py) has no validate() of its own.
        for name in ("position_m", "rpy_deg"):
            try:
                _finite_vector(name, getattr(self.camera.calibration_error, name), 3)
            except ValueError as e:
                raise ScenarioError(f"camera.calibration_error.{e}") from None

    def _validate_drake_configs(self) -> None:
        """Drake's own configs, checked by Drake: applied to a throwaway plant and simulator."""
        from pydrake.multibody.plant import ApplyMultibodyPlantConfig, MultibodyPlant
        from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
        from pydrake.systems.primitives import ConstantVectorSource

        step = self.plant_config.time_step
        if not (math.isfinite(step) and step > 0):
            raise ScenarioError(f"plant_config.time_step must be positive (the station's plant is discrete), "
                                f"got {step}")
        checks = (("plant_config", lambda: ApplyMultibodyPlantConfig(self.plant_config, MultibodyPlant(step))),
                  ("simulator_config", lambda: ApplySimulatorConfig(self.simulator_config,
                                                                    Simulator(ConstantVectorSource([0.0])))))
        for name, check in checks:
            try:
                check()
            except Exception as e:  # Drake raises RuntimeError/ValueError with its own one-line reason.
                raise ScenarioError(f"{name}: {_first_line(e)}") from None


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
        label = f"bad scenario {scenario_name} in {path.name}: " if scenario_name else f"bad scenario {path.name}: "
        result = _load(result, label, yaml_prefix="", where=path.name, filename=path, child_name=scenario_name)
    if data:
        result = _load(result, "bad scenario override: ", yaml_prefix="bad scenario override: ", where="--set",
                       data=data)
    result.validate()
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


def _load(defaults: Scenario, label: str, *, yaml_prefix: str, where: str, filename: Path | None = None,
          child_name: str | None = None, data: str | None = None) -> Scenario:
    """yaml_load_typed of a file's child or of a data string onto ``defaults``; its errors in one line."""
    import yaml

    source = {"filename": str(filename), "child_name": child_name} if filename is not None else {"data": data}
    try:
        return yaml_load_typed(schema=Scenario, defaults=defaults, retain_map_defaults=True, **source)
    except yaml.YAMLError as e:
        raise ScenarioError(yaml_prefix + _yaml_error(e, where)) from None
    except Exception as e:  # Drake's loader: RuntimeError, ValueError, TypeError, ... without the field's path.
        keys, message = _field_error(e)
        if keys and filename is not None:
            line = _line_of(filename.read_text(), ([child_name] if child_name else []) + keys)
            if line is not None:
                message = _with_line(message, line)
        raise ScenarioError(label + message) from None


def _yaml_error(e, where: str) -> str:
    """One line for a YAML syntax error, with its line and column."""
    mark = getattr(e, "problem_mark", None)
    problem = getattr(e, "problem", None) or _first_line(e)
    at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    return f"bad YAML in {where}{at}: {problem}"


def _first_line(e: Exception) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


_SCALARS = {float: "a number", int: "an integer", bool: "true or false", str: "a string"}


def _expected(schema) -> str:
    """What a value of ``schema`` looks like in YAML, for an error message."""
    if schema in _SCALARS:
        return _SCALARS[schema]
    origin, args = typing.get_origin(schema), typing.get_args(schema)
    if origin is list and args:
        inner = _SCALARS.get(args[0], "item").split(" ", 1)[-1]
        return f"a list of {inner}s" if not inner.endswith("s") else f"a list of {inner}"
    if origin is dict:
        return "a mapping"
    inner = [a for a in args if a is not type(None)]
    if len(inner) == 1:
        return f"{_expected(inner[0])} or null"
    return f"a mapping of {getattr(schema, '__name__', schema)} fields"


def _field_error(e: Exception) -> tuple[list, str]:
    """(the YAML keys of the offending field, one line naming it) for an exception of yaml_load_typed.

    Drake's loader recurses through ``_merge_yaml_dict_item_into_target(name=..., yaml_value=...,
    value_schema=...)`` per field, so the frames of the traceback spell out the field's path; its own
    message names at most the last key. Without such frames (another Drake) its first line is kept.
    """
    keys, item, mapping = [], None, None
    tb = e.__traceback__
    while tb is not None:
        frame = tb.tb_frame
        if frame.f_code.co_name == "_merge_yaml_dict_item_into_target":
            loc = frame.f_locals
            name = loc.get("name")
            if item is not None and loc.get("target") is item.get("target") and name == item.get("name"):
                pass  # the same field again (an Optional unwrapped)
            elif name == "_" and item is not None and isinstance(item.get("new_value"), list):
                keys.append(len(item["new_value"]))  # the list element being built
            else:
                keys.append(name)
            item, mapping = loc, None
        elif frame.f_code.co_name == "_merge_yaml_dict_into_target":
            mapping = frame.f_locals
        tb = tb.tb_next
    path = "".join(f"[{k}]" if isinstance(k, int) else f".{k}" for k in keys).lstrip(".")
    if mapping is not None and mapping.get("extra_yaml_names"):
        extra = mapping["extra_yaml_names"][0]
        known = ", ".join(mapping.get("schema_names") or [])
        where = f"{path}.{extra}" if path else str(extra)
        return keys + [extra], f"unknown field '{where}' (known here: {known})"
    if not keys:
        return [], _first_line(e)
    if item is not None and "value_schema" in item and "yaml_value" in item:
        return keys, f"field '{path}': expected {_expected(item['value_schema'])}, got {item['yaml_value']!r}"
    return keys, f"field '{path}': {_first_line(e)}"


def _with_line(message: str, line: int) -> str:
    """``field 'a.b': ...`` -> ``field 'a.b' (line N): ...`` (and the same for ``unknown field``)."""
    head, sep, rest = message.partition("': ")
    if sep:
        return f"{head}' (line {line}): {rest}"
    head, sep, rest = message.partition("' (known")
    return f"{head}' (line {line}) (known{rest}" if sep else message


def _line_of(text: str, keys: list) -> int | None:
    """1-based line of the YAML node at ``keys`` (mapping keys, list indices), following merge keys."""
    import yaml

    try:
        node = yaml.compose(text)
    except yaml.YAMLError:
        return None
    for key in keys:
        node = _yaml_child(node, key)
        if node is None:
            return None
    return node.start_mark.line + 1


def _yaml_child(node, key):
    import yaml

    if isinstance(node, yaml.SequenceNode) and isinstance(key, int):
        return node.value[key] if 0 <= key < len(node.value) else None
    if not isinstance(node, yaml.MappingNode):
        return None
    merged = []
    for k, v in node.value:
        if k.value == key:
            return v
        if k.value == "<<":
            merged.extend(v.value if isinstance(v, yaml.SequenceNode) else [v])
    for m in merged:
        found = _yaml_child(m, key)
        if found is not None:
            return found
    return None


def PoseFromConfig(position, rpy_deg) -> RigidTransform:
    """RigidTransform from a position (m) and roll-pitch-yaw (deg)."""
    return RigidTransform(RollPitchYaw(np.radians(np.asarray(rpy_deg, float))),
                          np.asarray(position, float))


def X_WR(scenario: Scenario | TrocarConfig | None = None) -> RigidTransform:
    """Pose of the RCM frame R in W: the trocar of ``scenario`` (a Scenario or its TrocarConfig; None: the
    default Scenario's). The one function every user of the trocar pose calls."""
    trocar = TrocarConfig() if scenario is None else getattr(scenario, "trocar", scenario)
    return PoseFromConfig(trocar.position, trocar.rpy_deg)


def X_WP(scenario: Scenario) -> RigidTransform:
    """Pose of the phantom frame P in W."""
    return PoseFromConfig(scenario.phantom.position, scenario.phantom.rpy_deg)


def replace(obj, **changes):
    """dataclasses.replace, re-exported for scenario tweaks in scripts and tests."""
    return dataclasses.replace(obj, **changes)
