"""The whole clipping procedure as one Diagram, and the main job that runs it.

``MakeClipPositioningDiagram(scenario, *, meshcat=None, hardware=False)`` wires

    station ─ camera.point_cloud, camera.X_WC ─▶ PointCloudSource ─▶ Segmenter ─▶ SplineLocalizer
    station ─ panda.state_estimated ─▶ OperatorGate ◀─ localization  (operator: scripted | terminal | meshcat)
                                           │ approved plan (or None = hold); termination event when done
                                      RcmController ─ panda.position ─▶ station
    sim only: ClipEvaluator (gate events + arm state) ─ placed_clips ─▶ station clips.placed
    with Meshcat: MeshcatPerception (cloud, splines, targets, the current target, the running plan); on
        hardware also the arm at its measured pose (procedure_parts.AddLiveScene)
    StopSource (the run's StopSwitch) ─ hold ─▶ RcmController; the same switch to the gate and the operator
    McapLogger taps every stage's output (placed clips included).

``RunProcedure(scenario, out_dir=...)`` builds it and calls ``Simulator.AdvanceTo``; the loop is the
diagram's: clip by clip the gate asks for a capture (so placed clips and the moved tool appear in later
clouds, as in the paper, which took clouds before each clip), the operator approves a target and then a
verified plan, the controller executes it, the operator closes the clip, the ClipEvaluator scores it
against the phantom's true centreline (docs/architecture.md "Metrics": lateral error along T's x axis
< 0.75 mm and the vessel within 20 deg of T's y axis) and the station shows a clip body there from then
on; when the procedure is done the gate's termination event ends the simulation. It writes
``report.json`` (true status), ``log.mcap`` and ``replay.html`` and prints a per-clip table.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder

from lapclip.diagrams.calibration import AddToolRegistration, MakeToolCheck
from lapclip.diagrams.procedure_parts import (  # noqa: F401 (look_at_phantom, check_phantom_in_view: used from here)
    AddLiveScene,
    centrelines_W,
    check_phantom_in_view,
    look_at_phantom,
    make_scene_query,
)
from lapclip.diagrams.procedure_report import make_report, print_table
from lapclip.diagrams.scenario import X_WP, X_WR, DumpScenario, Scenario
from lapclip.diagrams.station import MakeStation
from lapclip.models.robot import MakePandaPlant

# Clip scoring lives in lapclip.systems.clips (re-exported here for existing callers).
from lapclip.systems.clips.evaluate import (  # noqa: E402,F401
    CLIP_SIZE_M,
    JAW_HALF_LENGTH_M,
    MAX_ANGLE_ERROR_DEG,
    MAX_LATERAL_ERROR_M,
    evaluate_clip,
)
from lapclip.systems.rcm.cloud_clearance import clearance_summary
from lapclip.systems.types import PlacedClip


@dataclass
class ProcedureDiagram:
    """The built diagram and handles into it."""

    diagram: object
    station: object
    parts: object
    source: object
    segmenter: object
    localizer: object
    gate: object
    controller: object
    logger: object | None
    planner: object
    evaluator: object | None = None   # ClipEvaluator (simulation only)
    stop: object | None = None        # the run's StopSwitch: press(by) holds the arm within one control period


def MakeClipPositioningDiagram(scenario: Scenario, *, meshcat=None, hardware: bool = False, phantom=None,
                               log_path: str | Path | None = None, operator=None, on_clip=None,
                               lcm=None, stop=None) -> ProcedureDiagram:
    """Builds the whole-procedure diagram (see the module docstring).

    Args:
        scenario: the resolved Scenario.
        meshcat: draw the station (and, in RunProcedure, perception) in this Meshcat.
        hardware: swap the simulated station for the real arm's interface (same ports).
        phantom: a Phantom to use instead of the scenario's.
        log_path: write the MCAP log here (None: no logger).
        operator: an operator object (default: the one the scenario names).
        on_clip: callback(types.PlacedClip) when the simulation scores a closed clip (progress output).
        lcm: the hardware station's DrakeLcm (default: from scenario.hardware).
        stop: the run's StopSwitch (systems/operator/stop.py; default: a new one), wired to the controller's
            ``hold`` input (through a StopSource), the gate and the operator's ``attach_stop``; on the result.
    """
    from lapclip.systems.localizer.adjust import move_target
    from lapclip.systems.localizer.system import SplineLocalizer
    from lapclip.systems.operator.gate import OperatorGate
    from lapclip.systems.operator.operators import MakeOperator
    from lapclip.systems.operator.stop import StopSwitch
    from lapclip.systems.operator.stop_source import StopSource
    from lapclip.systems.pointcloud.source import PointCloudSource
    from lapclip.systems.rcm.controller import RcmController
    from lapclip.systems.rcm.planner import ClipPlanner
    from lapclip.systems.segmenter.segmenter import SegmenterSystem

    builder = DiagramBuilder()
    station, parts = MakeStation(scenario, meshcat, hardware=hardware, phantom=phantom, return_parts=True,
                                 lcm=lcm)
    builder.AddNamedSystem("station", station)

    source = builder.AddNamedSystem("point_cloud_source", PointCloudSource(scenario.preprocess))
    oracle = None
    if scenario.segmenter.use_ground_truth and hardware:
        raise ValueError("segmenter.use_ground_truth needs the simulated station (ground truth)")
    if scenario.segmenter.use_ground_truth:
        from lapclip.systems.segmenter.ground_truth import GeometricOracle

        oracle = GeometricOracle(parts.phantom, X_WP(scenario))
    segmenter = builder.AddNamedSystem("segmenter", SegmenterSystem(scenario.segmenter, segmenter=oracle))
    builder.Connect(source.GetOutputPort("cloud"), segmenter.GetInputPort("cloud"))
    # The localizer's trocar point is the scenario's (one source of truth for the bench layout).
    loc_config = dataclasses.replace(scenario.localizer, p_WR=[float(v) for v in X_WR(scenario).translation()])
    localizer = builder.AddNamedSystem("spline_localizer", SplineLocalizer(loc_config))
    builder.Connect(segmenter.GetOutputPort("segmentation"), localizer.GetInputPort("segmentation"))

    controller_plant, _, _ = MakePandaPlant()
    p_WR = X_WR(scenario).translation()
    # The planner runs in the gate's worker thread (systems/operator/planning.py): it gets a plant of its
    # own, so no plant is used by two threads.
    planner_plant, _, _ = MakePandaPlant()
    planner = ClipPlanner(planner_plant, X_WR(scenario), scenario.planner)
    # Clearance is checked against the capture each plan was made from, on the bench and on the arm alike.
    scene_query = make_scene_query(parts, scenario, hardware)

    def adjust(target, localization, shift_m):
        spline = localization.splines_W.get(target.vessel)
        return move_target(target, spline, shift_m, p_WR, loc_config.min_clip_angle_rad)

    stop = StopSwitch() if stop is None else stop
    if operator is None:
        operator = MakeOperator(scenario.operator, meshcat=meshcat, p_WR=p_WR, stop=stop)
    elif hasattr(operator, "attach_stop"):
        operator.attach_stop(stop)
    # In simulation each plan enters the diagram at the update after its request (deterministic runs); on
    # the real arm the gate polls, and the diagram runs on while the planner works.
    gate = builder.AddNamedSystem("operator_gate", OperatorGate(
        operator, planner, clips=operator.order, adjust_fn=adjust,
        scene_query=scene_query, wait_for_plans=not hardware, tool_check=MakeToolCheck(scenario), stop=stop))
    # The source's cloud, camera pose and capture trigger: the station's and the gate's, or through the tool
    # registration.
    AddToolRegistration(builder, station, gate, scenario, source)
    builder.Connect(localizer.GetOutputPort("localization"), gate.GetInputPort("localization"))
    builder.Connect(station.GetOutputPort("panda.state_estimated"), gate.GetInputPort("panda.state_estimated"))
    builder.Connect(source.GetOutputPort("cloud"), gate.GetInputPort("cloud"))

    controller = builder.AddNamedSystem("rcm_controller", RcmController(
        controller_plant, p_WR, scenario.controller))
    builder.Connect(station.GetOutputPort("panda.state_estimated"), controller.GetInputPort("panda.state_estimated"))
    builder.Connect(gate.GetOutputPort("plan"), controller.GetInputPort("plan"))
    stop_source = builder.AddNamedSystem("stop_source", StopSource(stop))  # STOP: obeyed before any plan
    builder.Connect(stop_source.GetOutputPort("hold"), controller.GetInputPort("hold"))
    builder.Connect(stop_source.GetOutputPort("by"), controller.GetInputPort("hold_by"))
    builder.Connect(controller.GetOutputPort("panda.position"), station.GetInputPort("panda.position"))
    builder.Connect(controller.GetOutputPort("status"), gate.GetInputPort("controller_status"))

    # Simulation only: each closed clip is scored against the true vessel and becomes a clip body.
    evaluator = None
    if not hardware:
        check_phantom_in_view(parts.phantom, scenario)
        from lapclip.systems.clips.system import ClipEvaluator

        eval_plant, _, _ = MakePandaPlant()
        evaluator = builder.AddNamedSystem("clip_evaluator", ClipEvaluator(
            eval_plant, centrelines_W(parts.phantom, scenario), on_clip=on_clip))
        builder.Connect(gate.GetOutputPort("events"), evaluator.GetInputPort("events"))
        builder.Connect(gate.GetOutputPort("records"), evaluator.GetInputPort("records"))
        builder.Connect(controller.GetOutputPort("status"), evaluator.GetInputPort("controller_status"))
        builder.Connect(station.GetOutputPort("panda.state_estimated"),
                        evaluator.GetInputPort("panda.state_estimated"))
        builder.Connect(evaluator.GetOutputPort("placed_clips"), station.GetInputPort("clips.placed"))
    if meshcat is not None:  # the live scene: perception, the current target, the running plan, the arm
        AddLiveScene(builder, meshcat, scenario, station=station, segmenter=segmenter, localizer=localizer,
                     gate=gate, hardware=hardware)

    logger = None
    if log_path is not None:
        from lapclip.systems.logger.system import McapLogger

        logger_plant, _, _ = MakePandaPlant()
        logger = builder.AddNamedSystem("mcap_logger", McapLogger(
            log_path, scenario.logging, plant=logger_plant, tf_frames=("panda_link8", "clip_tip"),
            X_WR=X_WR(scenario), scenario_yaml=DumpScenario(scenario)))
        taps = {"cloud": source.GetOutputPort("cloud"),
                "segmentation": segmenter.GetOutputPort("segmentation"),
                "localization": localizer.GetOutputPort("localization"),
                "plan": gate.GetOutputPort("plan"),
                "operator_events": gate.GetOutputPort("events"),
                "panda.state_estimated": station.GetOutputPort("panda.state_estimated"),
                "panda.position": controller.GetOutputPort("panda.position")}
        if evaluator is not None:
            taps["placed_clips"] = evaluator.GetOutputPort("placed_clips")
        for stage, system in (("point_cloud_source", source), ("segmenter", segmenter),
                              ("spline_localizer", localizer), ("operator_gate", gate),
                              ("rcm_controller", controller)):
            name = f"{stage}_status"
            if logger.HasInputPort(name):
                taps[name] = system.GetOutputPort("status")
        for name, port in taps.items():
            if logger.HasInputPort(name):
                builder.Connect(port, logger.GetInputPort(name))
    diagram = builder.Build()
    return ProcedureDiagram(diagram, station, parts, source, segmenter, localizer, gate, controller, logger,
                            planner, evaluator, stop)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C (the run stops with the arm holding and writes its report)."""


def _sigterm_as_interrupt(seen: dict):
    """Installs SIGTERM -> _Terminated for the run (main thread only; ``seen["signal"]`` records it);
    returns the restore function."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        seen["signal"] = "SIGTERM"
        raise _Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, previous)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _never_catch_up(simulator, rate: float, slack_s: float = 0.02):
    """On the real arm, a diagram that fell behind the wall clock (a long perception step) must not then
    run faster than real time to catch up: the planned joint path would reach the robot faster than
    planned. Drake's pacing catches up; this check (in the run's monitor) re-anchors it
    (``ResetStatistics``) whenever the diagram is more than ``slack_s`` behind, so sim time never runs
    ahead of its pace."""
    def check(root_context):
        sim_elapsed = root_context.get_time() - _anchor["t_sim"]
        wall_elapsed = time.monotonic() - _anchor["t_wall"]
        if wall_elapsed * rate - sim_elapsed > slack_s:
            simulator.ResetStatistics()
            _anchor.update(t_sim=root_context.get_time(), t_wall=time.monotonic())
            _anchor["resets"] += 1

    _anchor = {"t_sim": 0.0, "t_wall": time.monotonic(), "resets": 0}
    return check


def _raise_if_interrupted(seen: dict, interrupted) -> None:
    """A Ctrl-C / SIGTERM whose KeyboardInterrupt a compiled callback swallowed (drake's log sink prints
    "LOG ERROR ... KeyboardInterrupt" and goes on) still ends the run: its handler recorded it, and the run
    checks that record before it starts and after every simulator step."""
    if seen["signal"] is not None or (interrupted is not None and interrupted()):
        raise KeyboardInterrupt(seen["signal"] or "interrupted")


def RunProcedure(scenario: Scenario, *, out_dir: str | Path | None = None, meshcat=None, phantom=None,
                 operator=None, quiet: bool = False, hardware: bool = False, lcm=None,
                 realtime_rate: float | None = None, before_start=None, stop=None, interrupted=None) -> dict:
    """Builds the diagram, runs it until the gate ends it (or simulation_duration), and reports.

    The whole run loop is the diagram's: the gate requests captures and ends the simulation through its
    termination event, the ClipEvaluator scores and places clips (simulation), MeshcatPerception draws
    perception and the McapLogger logs every stage. This function only builds, calls
    ``Simulator.AdvanceTo`` and writes report.json (status ``completed``, ``aborted``, ``interrupted``,
    ``timeout`` or ``fault: ...``), log.mcap and replay.html to ``out_dir``. The same code runs the real
    arm (``hardware=True``, ``realtime_rate=1``). Ctrl-C and SIGTERM end the run as "interrupted".

    Args:
        before_start: callback(built, simulator) after Initialize, before time advances (hardware: wait
            for the robot's status).
        stop: the run's StopSwitch (default: a new one, on ``built.stop`` for ``before_start``): its press holds
            the arm within one control period and stops the gate (docs/architecture.md, "The operator's station").
        interrupted: callable, True once a Ctrl-C / SIGTERM came (the CLI's ``INTERRUPTS.pending``): the run
            then ends as "interrupted" before it starts or after the current step, even where the signal's
            KeyboardInterrupt was swallowed on its way.
    Returns:
        the report dict (docs/architecture.md keys, plus per-clip diagnostics).
    """
    from pydrake.systems.analysis import SimulatorStatus
    from pydrake.systems.framework import EventStatus

    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log.mcap" if out is not None else None
    record_html = out is not None and not hardware
    interactive = operator is None and scenario.operator.kind in ("meshcat", "page")
    realtime_rate = realtime_rate or scenario.simulator_config.target_realtime_rate or None  # 0: as fast as it can
    if interactive and realtime_rate is None:
        realtime_rate = 1.0  # the operator clicks in wall-clock time; sim time must not run away
    if meshcat is None and (record_html or interactive):
        from lapclip.systems.operator.station.access import meshcat_host, start_meshcat

        meshcat = start_meshcat(meshcat_host(scenario.operator))  # loopback unless the page's opt-in
    wall_start = time.perf_counter()

    def on_clip(c: PlacedClip):
        if not quiet:
            print(f"[{c.t_s:7.2f} s] clip on {c.vessel} {c.index}: lateral "
                  f"{c.lateral_error_m * 1e3:.3f} mm, {'ok' if c.success else 'FAIL ' + c.reason}", flush=True)

    built = MakeClipPositioningDiagram(scenario, meshcat=meshcat, phantom=phantom, log_path=log_path,
                                       operator=operator, on_clip=on_clip, hardware=hardware, lcm=lcm, stop=stop)
    simulator = Simulator(built.diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    seen = {"signal": None}
    pace = None
    if realtime_rate is not None:
        simulator.set_target_realtime_rate(realtime_rate)
        if hardware:
            pace = _never_catch_up(simulator, realtime_rate)
    did_nothing = EventStatus.DidNothing()

    def monitor(root_context):  # after every step (a Python call: keep it short)
        _raise_if_interrupted(seen, interrupted)
        if pace is not None:
            pace(root_context)
        return did_nothing

    simulator.set_monitor(monitor)
    root = simulator.get_mutable_context()
    gate_context = built.gate.GetMyContextFromRoot(root)
    if meshcat is not None:
        look_at_phantom(meshcat, built.parts.phantom if built.parts else None, scenario)
    if interactive and not quiet and scenario.operator.kind == "meshcat":  # (the operator's page prints its own)
        print(f"operator: open {meshcat.web_url()} and answer in the page (Ctrl-C ends the run, arm holding)",
              flush=True)
    if meshcat is not None and record_html:
        # The live page shows the arm where it is while the run records it for replay.html.
        meshcat.StartRecording(set_visualizations_while_recording=True)
    restore = _sigterm_as_interrupt(seen)
    status = "running"
    try:
        _raise_if_interrupted(seen, interrupted)
        simulator.Initialize()
        if before_start is not None:
            before_start(built, simulator)
        result = simulator.AdvanceTo(scenario.simulation_duration)
        outcome, reason = built.gate.outcome(gate_context)
        if result.reason() != SimulatorStatus.ReturnReason.kReachedTerminationCondition or not outcome:
            status = "timeout"
        elif outcome == "completed":
            status = "completed"
        elif outcome == "aborted":
            status = "aborted"
        else:
            status = f"fault: {reason.splitlines()[0] if reason else 'unknown'}"
    except KeyboardInterrupt:
        status = "interrupted"
    except Exception as e:  # A fault anywhere: the simulation stops (the arm holds), the report says why.
        from lapclip.systems.operator.gate_core import caused_by_interrupt

        text = str(e).strip().splitlines()
        status = "interrupted" if caused_by_interrupt(e) else f"fault: {type(e).__name__}: {text[0] if text else ''}"
    finally:
        restore()
        if built.logger is not None:
            try:  # A last publish so the log holds the final events and statuses.
                built.diagram.ForcedPublish(root)
            except Exception:
                pass
            built.logger.close()
    report = make_report(built, root, scenario, status, sim_s=root.get_time(),
                          wall_s=time.perf_counter() - wall_start)
    if out is not None:
        _write_atomic(out / "report.json", json.dumps(report, indent=2))
        if meshcat is not None and record_html:
            meshcat.StopRecording()
            meshcat.PublishRecording()
            _write_atomic(out / "replay.html", meshcat.StaticHtml())
    if not quiet:
        print_table(report)
        if status != "completed":
            print(f"procedure ended early: {status}")
    return report


def RunProcedures(scenario: Scenario, *, n_phantoms: int, out_dir: str | Path, meshcat=None,
                  interrupted=None) -> dict:
    """Runs the procedure on n novel phantoms (seeds phantom.seed, +1, ...); writes one report each
    (out_dir/phantom_<seed>/) and summary.json: clips succeeded / attempted, re-acquisitions."""
    import copy

    out = Path(out_dir)
    reports = []
    for k in range(n_phantoms):
        s = copy.deepcopy(scenario)
        s.phantom.seed = scenario.phantom.seed + k
        print(f"=== phantom seed {s.phantom.seed} ({k + 1}/{n_phantoms}) ===", flush=True)
        reports.append(RunProcedure(s, out_dir=out / f"phantom_{s.phantom.seed}", interrupted=interrupted))
        if reports[-1]["status"] == "interrupted":
            break
    summary = {
        "phantom_seeds": [r["phantom_seed"] for r in reports],
        "statuses": [r["status"] for r in reports] + ["not run"] * (n_phantoms - len(reports)),
        "success_count": sum(r["success_count"] for r in reports),
        "clip_count": sum(r["clip_count"] for r in reports),
        "reacquisitions": sum(c["reacquisitions"] for r in reports for c in r["clips"]),
        "lateral_errors_mm": [c["lateral_error_mm"] for r in reports for c in r["clips"]],
        **clearance_summary([c for r in reports for c in r["clips"]]),
        "wall_s": sum(r["wall_s"] for r in reports), "sim_s": sum(r["sim_s"] for r in reports),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"over {n_phantoms} phantoms: {summary['success_count']} / {summary['clip_count']} clips, "
          f"{summary['reacquisitions']} re-acquisitions, clearance |cloud - truth| <= "
          f"{summary['clearance_disagreement_mm']} mm")
    return summary
