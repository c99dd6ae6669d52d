"""The whole clipping procedure as one Diagram, and the main job that runs it.

``MakeClipPositioningDiagram(scenario, *, meshcat=None, hardware=False)`` wires

    station ─ camera.point_cloud, camera.X_WC ─▶ PointCloudSource ─▶ Segmenter ─▶ SplineLocalizer
    station ─ panda.state_estimated ─▶ OperatorGate ◀─ localization  (operator: scripted | terminal | meshcat)
                                           │ approved plan (or None = hold); termination event when done
                                      RcmController ─ panda.position ─▶ station
    sim only: ClipEvaluator (gate events + arm state) ─ placed_clips ─▶ station clips.placed
    with Meshcat: MeshcatPerception (cloud, splines, targets, plans)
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
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder

from lapclip.diagrams.calibration import AddToolRegistration, MakeToolCheck, clip_corrections_mm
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
from lapclip.systems.rcm.cloud_clearance import clearance_summary, plan_clearances_mm
from lapclip.systems.types import VESSELS, ClipRecord, PlacedClip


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


def _make_scene_query(parts, scenario, hardware: bool):
    """The shaft clearance check scenario.planner.clearance names; simulation: the phantom meshes beside it."""
    from lapclip.systems.clips.clearance import ShaftClearance
    from lapclip.systems.rcm.cloud_clearance import scene_query_for

    truth = None if hardware or scenario.planner.clearance == "none" else ShaftClearance(parts.phantom, X_WP(scenario))
    return scene_query_for(scenario.planner, X_WR(scenario), truth=truth, hardware=hardware)


def MakeClipPositioningDiagram(scenario: Scenario, *, meshcat=None, hardware: bool = False, phantom=None,
                               log_path: str | Path | None = None, operator=None, on_clip=None,
                               lcm=None) -> ProcedureDiagram:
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
    """
    from lapclip.systems.localizer.adjust import move_target
    from lapclip.systems.localizer.system import SplineLocalizer
    from lapclip.systems.operator.gate import OperatorGate
    from lapclip.systems.operator.operators import MakeOperator
    from lapclip.systems.pointcloud.source import PointCloudSource
    from lapclip.systems.rcm.controller import RcmController
    from lapclip.systems.rcm.planner import ClipPlanner
    from lapclip.systems.segmenter.segmenter import SegmenterSystem

    builder = DiagramBuilder()
    station, parts = MakeStation(scenario, meshcat, hardware=hardware, phantom=phantom, return_parts=True,
                                 lcm=lcm)
    builder.AddNamedSystem("station", station)

    source = builder.AddNamedSystem("point_cloud_source", PointCloudSource(scenario.preprocess))
    builder.Connect(station.GetOutputPort("camera.point_cloud"), source.GetInputPort("point_cloud"))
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
    scene_query = _make_scene_query(parts, scenario, hardware)

    def adjust(target, localization, shift_m):
        spline = localization.splines_W.get(target.vessel)
        return move_target(target, spline, shift_m, p_WR, loc_config.min_clip_angle_rad)

    if operator is None:
        operator = MakeOperator(scenario.operator, meshcat=meshcat, p_WR=p_WR)
    # In simulation each plan enters the diagram at the update after its request (deterministic runs); on
    # the real arm the gate polls, and the diagram runs on while the planner works.
    gate = builder.AddNamedSystem("operator_gate", OperatorGate(
        operator, planner, clips=operator.order, adjust_fn=adjust,
        scene_query=scene_query, wait_for_plans=not hardware, tool_check=MakeToolCheck(scenario)))
    # The source's camera pose and capture trigger: the station's and the gate's, or through the tool registration.
    AddToolRegistration(builder, station, gate, scenario, source)
    builder.Connect(localizer.GetOutputPort("localization"), gate.GetInputPort("localization"))
    builder.Connect(station.GetOutputPort("panda.state_estimated"), gate.GetInputPort("panda.state_estimated"))
    builder.Connect(source.GetOutputPort("cloud"), gate.GetInputPort("cloud"))

    controller = builder.AddNamedSystem("rcm_controller", RcmController(
        controller_plant, p_WR, scenario.controller))
    builder.Connect(station.GetOutputPort("panda.state_estimated"), controller.GetInputPort("panda.state_estimated"))
    builder.Connect(gate.GetOutputPort("plan"), controller.GetInputPort("plan"))
    builder.Connect(controller.GetOutputPort("panda.position"), station.GetInputPort("panda.position"))
    builder.Connect(controller.GetOutputPort("status"), gate.GetInputPort("controller_status"))

    # Simulation only: each closed clip is scored against the true vessel and becomes a clip body.
    evaluator = None
    if not hardware:
        check_phantom_in_view(parts.phantom, scenario)
        from lapclip.systems.clips.system import ClipEvaluator

        eval_plant, _, _ = MakePandaPlant()
        evaluator = builder.AddNamedSystem("clip_evaluator", ClipEvaluator(
            eval_plant, _centrelines_W(parts.phantom, scenario), on_clip=on_clip))
        builder.Connect(gate.GetOutputPort("events"), evaluator.GetInputPort("events"))
        builder.Connect(gate.GetOutputPort("records"), evaluator.GetInputPort("records"))
        builder.Connect(controller.GetOutputPort("status"), evaluator.GetInputPort("controller_status"))
        builder.Connect(station.GetOutputPort("panda.state_estimated"),
                        evaluator.GetInputPort("panda.state_estimated"))
        builder.Connect(evaluator.GetOutputPort("placed_clips"), station.GetInputPort("clips.placed"))
    if meshcat is not None:
        from lapclip.systems.viz.system import MeshcatPerception

        drawing = builder.AddNamedSystem("meshcat_perception", MeshcatPerception(meshcat))
        builder.Connect(segmenter.GetOutputPort("segmentation"), drawing.GetInputPort("segmentation"))
        builder.Connect(localizer.GetOutputPort("localization"), drawing.GetInputPort("localization"))
        builder.Connect(gate.GetOutputPort("plan"), drawing.GetInputPort("plan"))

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
                            planner, evaluator)


def check_phantom_in_view(phantom, scenario) -> None:
    """Raises ValueError when neither vessel's target region is in the simulated camera's view
    (in front of the camera, within its depth range and its image): such a run could only end in
    captures with "no spline"."""
    from lapclip.systems.pointcloud.camera import camera_pose, render_intrinsics

    X_CW = camera_pose(scenario.camera).inverse()
    w, h, fx, fy, cx, cy = render_intrinsics(scenario.camera, 1.0)
    X = X_WP(scenario)
    for vessel in VESSELS:
        line = phantom.vessels[vessel].centreline
        p_C = X_CW.multiply(X.multiply(np.asarray(line, float).T)).T
        z = p_C[:, 2]
        ok = (z > scenario.camera.depth_min) & (z < scenario.camera.depth_max)
        u = fx * p_C[:, 0] / np.where(ok, z, 1.0) + cx
        v = fy * p_C[:, 1] / np.where(ok, z, 1.0) + cy
        if np.any(ok & (u >= 0) & (u < w) & (v >= 0) & (v < h)):
            return
    raise ValueError("nothing of the phantom is in view of the camera (neither vessel projects into its "
                     f"image from camera.position {list(scenario.camera.position)}): check camera and "
                     "phantom.position")


def look_at_phantom(meshcat, phantom, scenario) -> None:
    """Points the Meshcat camera at the target regions (they fill the view), from the bench camera's side."""
    from lapclip.systems.pointcloud.camera import camera_pose

    X = X_WP(scenario)
    if phantom is not None:
        target = np.mean([X.multiply(np.asarray(c, float)) for c in phantom.target_centres.values()], axis=0)
    else:
        target = X.translation() + [0.05, 0.0, 0.04]
    eye = camera_pose(scenario.camera).translation()
    d = eye - target
    meshcat.SetCameraPose(target + 0.22 * d / np.linalg.norm(d), target)


def _centrelines_W(phantom, scenario) -> dict:
    X = X_WP(scenario)
    return {name: X.multiply(np.asarray(v.centreline, float).T).T for name, v in phantom.vessels.items()}


def _print_table(report: dict, stream=sys.stdout) -> None:
    print(f"{'vessel':<14} {'clip':>4} {'result':>8} {'lateral mm':>10} {'angle deg':>9} {'RCM max mm':>10} "
          f"{'re-acq':>6}  note", file=stream)
    for c in report["clips"]:
        lat = "-" if c["lateral_error_mm"] is None else f"{c['lateral_error_mm']:.3f}"
        ang = "-" if c["angle_error_deg"] is None else f"{c['angle_error_deg']:.1f}"
        rcm = "-" if c["rcm_max_error_mm"] is None else f"{c['rcm_max_error_mm']:.3f}"
        truth = report["ground_truth"]
        result = ("ok" if c["success"] else "FAIL") if truth else ("closed" if c["status"] == "closed" else "FAIL")
        print(f"{c['vessel']:<14} {c['index']:>4} {result:>8} {lat:>10} {ang:>9} "
              f"{rcm:>10} {c['reacquisitions']:>6}  {c['note']}", file=stream)
    counted = (f"clips succeeded: {report['success_count']} / {report['clip_count']}"
               if report["ground_truth"] else
               f"clips closed: {report['closed_count']} / {report['clip_count']} (no ground truth on this station)")
    print(f"{counted}   sim {report['sim_s']:.1f} s in {report['wall_s']:.1f} s wall", file=stream)


def _num(x, scale=1.0):
    return None if x is None or not np.isfinite(x) else float(x) * scale


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled like Ctrl-C (the run stops with the arm holding and writes its report)."""


def _sigterm_as_interrupt():
    """Installs SIGTERM -> _Terminated for the run (main thread only); returns the restore function."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        raise _Terminated()

    previous = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, previous)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _never_catch_up(simulator, rate: float, slack_s: float = 0.02) -> None:
    """On the real arm, a diagram that fell behind the wall clock (a long perception step) must not then
    run faster than real time to catch up: the planned joint path would reach the robot faster than
    planned. Drake's pacing catches up; this monitor re-anchors it (``ResetStatistics``) whenever the
    diagram is more than ``slack_s`` behind, so sim time never runs ahead of its pace."""
    from pydrake.systems.framework import EventStatus

    def monitor(root_context):
        sim_elapsed = root_context.get_time() - _anchor["t_sim"]
        wall_elapsed = time.monotonic() - _anchor["t_wall"]
        if wall_elapsed * rate - sim_elapsed > slack_s:
            simulator.ResetStatistics()
            _anchor.update(t_sim=root_context.get_time(), t_wall=time.monotonic())
            _anchor["resets"] += 1
        return EventStatus.DidNothing()

    _anchor = {"t_sim": 0.0, "t_wall": time.monotonic(), "resets": 0}
    simulator.set_monitor(monitor)


def RunProcedure(scenario: Scenario, *, out_dir: str | Path | None = None, meshcat=None, phantom=None,
                 operator=None, quiet: bool = False, hardware: bool = False, lcm=None,
                 realtime_rate: float | None = None, before_start=None) -> dict:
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
    Returns:
        the report dict (docs/architecture.md keys, plus per-clip diagnostics).
    """
    from pydrake.systems.analysis import SimulatorStatus

    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log.mcap" if out is not None else None
    record_html = out is not None and not hardware
    interactive = operator is None and scenario.operator.kind == "meshcat"
    realtime_rate = realtime_rate or scenario.simulator_config.target_realtime_rate or None  # 0: as fast as it can
    if interactive and realtime_rate is None:
        realtime_rate = 1.0  # the operator clicks in wall-clock time; sim time must not run away
    if meshcat is None and (record_html or interactive):
        from pydrake.geometry import StartMeshcat

        meshcat = StartMeshcat()
    wall_start = time.perf_counter()

    def on_clip(c: PlacedClip):
        if not quiet:
            print(f"[{c.t_s:7.2f} s] clip on {c.vessel} {c.index}: lateral "
                  f"{c.lateral_error_m * 1e3:.3f} mm, {'ok' if c.success else 'FAIL ' + c.reason}", flush=True)

    built = MakeClipPositioningDiagram(scenario, meshcat=meshcat, phantom=phantom, log_path=log_path,
                                       operator=operator, on_clip=on_clip, hardware=hardware, lcm=lcm)
    simulator = Simulator(built.diagram)
    ApplySimulatorConfig(scenario.simulator_config, simulator)
    if realtime_rate is not None:
        simulator.set_target_realtime_rate(realtime_rate)
        if hardware:
            _never_catch_up(simulator, realtime_rate)
    root = simulator.get_mutable_context()
    gate_context = built.gate.GetMyContextFromRoot(root)
    if meshcat is not None:
        look_at_phantom(meshcat, built.parts.phantom if built.parts else None, scenario)
    if interactive and not quiet:
        print(f"operator: open {meshcat.web_url()} and answer in the page (Ctrl-C ends the run, arm holding)",
              flush=True)
    if meshcat is not None and record_html:
        meshcat.StartRecording(set_visualizations_while_recording=False)
    restore = _sigterm_as_interrupt()
    status = "running"
    try:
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
        text = str(e).strip().splitlines()
        status = f"fault: {type(e).__name__}: {text[0] if text else ''}"
    finally:
        restore()
        if built.logger is not None:
            try:  # A last publish so the log holds the final events and statuses.
                built.diagram.ForcedPublish(root)
            except Exception:
                pass
            built.logger.close()
    report = _make_report(built, root, scenario, status, sim_s=root.get_time(),
                          wall_s=time.perf_counter() - wall_start)
    if out is not None:
        _write_atomic(out / "report.json", json.dumps(report, indent=2))
        if meshcat is not None and record_html:
            meshcat.StopRecording()
            meshcat.PublishRecording()
            _write_atomic(out / "replay.html", meshcat.StaticHtml())
    if not quiet:
        _print_table(report)
        if status != "completed":
            print(f"procedure ended early: {status}")
    return report


def _make_report(built, root, scenario, status, *, sim_s, wall_s) -> dict:
    """report.json (docs/architecture.md, "Outputs") from the gate's ClipRecords, the evaluator's
    PlacedClips (matched by vessel and index) and its per-plan RCM maxima (matched by the record's plan ids)."""
    gate_context = built.gate.GetMyContextFromRoot(root)
    placed: tuple[PlacedClip, ...] = ()
    rcm_max: dict[str, float] = {}
    if built.evaluator is not None:
        ev_context = built.evaluator.GetMyContextFromRoot(root)
        placed = built.evaluator.GetOutputPort("placed_clips").Eval(ev_context)
        rcm_max = built.evaluator.GetOutputPort("rcm_max").Eval(ev_context)
    clips = []
    record: ClipRecord
    for record in built.gate.records(gate_context):
        ev = next((c for c in placed if (c.vessel, c.index) == (record.vessel, record.index)), None)
        # Over every motion of this clip: its approach/insert plan and its retraction.
        rcm_values = [rcm_max[pid] for pid in record.plan_ids if pid in rcm_max]
        rcm = max(rcm_values) if rcm_values else None
        if record.reason:
            note = record.reason
        elif ev is not None:
            note = ev.reason or "clip placed"
        elif record.status == "closed":
            note = "clip closed (no ground truth on this station)"
        elif record.status == "pending":
            note = f"not finished: the procedure ended ({status})"
        else:
            note = record.status
        clips.append({
            "vessel": record.vessel, "index": int(record.index),
            "success": bool(ev is not None and ev.success),
            "lateral_error_mm": _num(ev.lateral_error_m, 1e3) if ev else None,
            "angle_error_deg": _num(math.degrees(ev.angle_error_rad)) if ev else None,
            "rcm_max_error_mm": _num(rcm, 1e3),
            "reacquisitions": int(record.reacquisitions),
            "target_error_mm": _num(ev.target_error_m, 1e3) if ev else None,
            "tip_error_mm": _num(ev.tip_error_m, 1e3) if ev else None,
            "tracking_error_mm": _num(ev.tracking_error_m, 1e3) if ev else None,
            **plan_clearances_mm(built.gate.GetOutputPort("events").Eval(gate_context), record.plan_ids),
            **clip_corrections_mm(built.gate.GetOutputPort("events").Eval(gate_context), record),
            "status": record.status,
            "note": note,
        })
    return {"clips": clips, "success_count": int(sum(c["success"] for c in clips)),
            "closed_count": int(sum(c["status"] == "closed" for c in clips)),
            "ground_truth": built.evaluator is not None, "clip_count": len(clips), "wall_s": float(wall_s),
            "sim_s": float(sim_s),
            "phantom_seed": None if scenario.phantom.directory else int(scenario.phantom.seed),
            "status": status}


def RunProcedures(scenario: Scenario, *, n_phantoms: int, out_dir: str | Path, meshcat=None) -> dict:
    """Runs the procedure on n novel phantoms (seeds phantom.seed, +1, ...); writes one report each
    (out_dir/phantom_<seed>/) and summary.json: clips succeeded / attempted, re-acquisitions."""
    import copy

    out = Path(out_dir)
    reports = []
    for k in range(n_phantoms):
        s = copy.deepcopy(scenario)
        s.phantom.seed = scenario.phantom.seed + k
        print(f"=== phantom seed {s.phantom.seed} ({k + 1}/{n_phantoms}) ===", flush=True)
        reports.append(RunProcedure(s, out_dir=out / f"phantom_{s.phantom.seed}"))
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
