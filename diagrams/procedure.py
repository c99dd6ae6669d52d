"""The whole clipping procedure as one Diagram, and the main job that runs it.

``MakeClipPositioningDiagram(scenario, *, meshcat=None, hardware=False)`` wires

    station ─ camera.point_cloud, camera.X_WC ─▶ PointCloudSource ─▶ Segmenter ─▶ SplineLocalizer
    station ─ panda.state_estimated ─▶ OperatorGate ◀─ localization        (operator: scripted | terminal)
                                           │ approved plan (or None = hold)
                                      RcmController ─ panda.position ─▶ station
    McapLogger taps every stage's output.

``RunProcedure(scenario, out_dir=...)`` simulates it until the gate is done: clip by clip the gate asks
for a capture (so placed clips and the moved tool appear in later clouds, as in the paper, which took
clouds before each clip), the operator approves a target and then a verified plan, the controller
executes it, the operator closes the clip, and the simulation evaluates the clip against the phantom's
true centreline (architecture.md "Metrics": lateral error along T's x axis < 0.75 mm and the vessel
within 20 deg of T's y axis) and places a clip body there that the camera sees from then on. It writes
``report.json``, ``log.mcap`` and ``replay.html`` and prints a per-clip table.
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
from pydrake.geometry import Box, GeometryInstance, PerceptionProperties, IllustrationProperties, RenderLabel, Rgba
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from lapclip.models.robot import MakePandaPlant
from lapclip.systems.types import CLASS_RENDER_LABEL_OFFSET, BACKGROUND, VESSELS

from .scenario import DumpScenario, Scenario, X_WP, X_WR
from .station import MakeStation

# Clip evaluation thresholds (architecture.md "Metrics").
MAX_LATERAL_ERROR_M = 0.75e-3
MAX_ANGLE_ERROR_DEG = 20.0
JAW_HALF_LENGTH_M = 0.0115
CLIP_SIZE_M = (0.0075, 0.0015, 0.009)  # across the jaws (T x), along the vessel (T y), along the shaft (T z)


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


def _make_scene_query(parts, scenario):
    """Minimum distance (m) from the clip applier's shaft to the phantom, for plan verification."""
    from .clearance import ShaftClearance

    return ShaftClearance(parts.phantom, X_WP(scenario))


def MakeClipPositioningDiagram(scenario: Scenario, *, meshcat=None, hardware: bool = False, phantom=None,
                               log_path: str | Path | None = None, operator=None) -> ProcedureDiagram:
    """Builds the whole-procedure diagram (see the module docstring).

    Args:
        scenario: the resolved Scenario.
        meshcat: draw the station (and, in RunProcedure, perception) in this Meshcat.
        hardware: swap the simulated station for the real arm's interface (same ports).
        phantom: a Phantom to use instead of the scenario's.
        log_path: write the MCAP log here (None: no logger).
        operator: an operator object (default: the one the scenario names).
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
    station, parts = MakeStation(scenario, meshcat, hardware=hardware, phantom=phantom, return_parts=True)
    builder.AddNamedSystem("station", station)

    source = builder.AddNamedSystem("point_cloud_source", PointCloudSource(scenario.preprocess))
    builder.Connect(station.GetOutputPort("camera.point_cloud"), source.GetInputPort("point_cloud"))
    builder.Connect(station.GetOutputPort("camera.X_WC"), source.GetInputPort("X_WC"))
    oracle = None
    if scenario.segmenter.use_ground_truth and hardware:
        raise ValueError("segmenter.use_ground_truth needs the simulated station (ground truth)")
    if scenario.segmenter.use_ground_truth:
        from .ground_truth import GeometricOracle

        oracle = GeometricOracle(parts.phantom, X_WP(scenario))
    segmenter = builder.AddNamedSystem("segmenter", SegmenterSystem(scenario.segmenter, segmenter=oracle))
    builder.Connect(source.GetOutputPort("cloud"), segmenter.GetInputPort("cloud"))
    # The localizer's trocar point is the scenario's (one source of truth for the bench layout).
    loc_config = dataclasses.replace(scenario.localizer, p_WR=[float(v) for v in X_WR(scenario).translation()])
    localizer = builder.AddNamedSystem("spline_localizer", SplineLocalizer(loc_config))
    builder.Connect(segmenter.GetOutputPort("segmentation"), localizer.GetInputPort("segmentation"))

    controller_plant, _, _ = MakePandaPlant()
    p_WR = X_WR(scenario).translation()
    planner = ClipPlanner(controller_plant, X_WR(scenario), scenario.planner)
    # Clearance is checked against the phantom model in simulation; on hardware there is no model of
    # the patient's tissue, so plans are verified without it (the operator reviews every motion).
    scene_query = None if hardware else _make_scene_query(parts, scenario)

    def adjust(target, localization, shift_m):
        spline = localization.splines_W.get(target.vessel)
        return move_target(target, spline, shift_m, p_WR, math.radians(loc_config.min_clip_angle_deg))

    if operator is None:
        operator = MakeOperator(scenario.operator)
    gate = builder.AddNamedSystem("operator_gate", OperatorGate(
        operator, planner, clips=operator.order if hasattr(operator, "order") else None, adjust_fn=adjust,
        scene_query=scene_query))
    builder.Connect(localizer.GetOutputPort("localization"), gate.GetInputPort("localization"))
    builder.Connect(station.GetOutputPort("panda.state_estimated"), gate.GetInputPort("panda.state_estimated"))
    builder.Connect(gate.GetOutputPort("capture_request"), source.GetInputPort("capture_request"))

    controller = builder.AddNamedSystem("rcm_controller", RcmController(
        controller_plant, p_WR, scenario.controller))
    builder.Connect(station.GetOutputPort("panda.state_estimated"), controller.GetInputPort("panda.state_estimated"))
    builder.Connect(gate.GetOutputPort("plan"), controller.GetInputPort("plan"))
    builder.Connect(controller.GetOutputPort("panda.position"), station.GetInputPort("panda.position"))
    builder.Connect(controller.GetOutputPort("status"), gate.GetInputPort("controller_status"))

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
                            planner)


def evaluate_clip(X_WT: RigidTransform, centreline_W: np.ndarray) -> dict:
    """Scores a closed clip against the vessel's true centreline (architecture.md "Metrics").

    The vessel must cross the jaw plane (spanned by T's x and z axes, normal T y) between the jaws.
    lateral error = |(c - p_WT) . x_T| where c is that crossing point; angle error = angle between the
    vessel's tangent at c and T's y axis (0..90 deg). Success: lateral < 0.75 mm, angle < 20 deg and the
    crossing within the jaws' length along the shaft.

    Args:
        X_WT: the tip frame at closing. centreline_W: (M, 3) true centreline in W.
    Returns:
        dict(lateral_error_m, angle_error_deg, along_shaft_m, success, reason).
    """
    R = X_WT.rotation().matrix()
    p = X_WT.translation()
    c = np.asarray(centreline_W, float)
    d = (c - p) @ R[:, 1]
    crossings = np.flatnonzero(np.sign(d[:-1]) * np.sign(d[1:]) <= 0)
    if len(crossings) == 0:
        i = int(np.argmin(np.linalg.norm(c - p, axis=1)))
        return dict(lateral_error_m=float(np.linalg.norm(c[i] - p)), angle_error_deg=float("nan"),
                    along_shaft_m=float("nan"), success=False, reason="vessel does not cross the jaw plane")
    best = None
    for i in crossings:
        a, b = c[i], c[i + 1]
        w = d[i] / (d[i] - d[i + 1]) if d[i] != d[i + 1] else 0.0
        x = a + w * (b - a)
        dist = np.linalg.norm(x - p)
        if best is None or dist < best[0]:
            best = (dist, x, (b - a) / max(np.linalg.norm(b - a), 1e-12))
    _, x, tangent = best
    lateral = abs(float((x - p) @ R[:, 0]))
    along = float((x - p) @ R[:, 2])
    angle = math.degrees(math.acos(min(1.0, abs(float(tangent @ R[:, 1])))))
    inside = abs(along) <= JAW_HALF_LENGTH_M
    success = lateral < MAX_LATERAL_ERROR_M and angle < MAX_ANGLE_ERROR_DEG and inside
    reason = "" if success else (
        "vessel outside the jaws" if not inside else
        f"lateral error {lateral * 1e3:.2f} mm" if lateral >= MAX_LATERAL_ERROR_M else f"angle {angle:.1f} deg")
    return dict(lateral_error_m=lateral, angle_error_deg=angle, along_shaft_m=along, success=bool(success),
                reason=reason)


def PlaceClip(scene_graph, scene_graph_context, source_id, X_WT: RigidTransform, name: str):
    """Adds a closed clip body at the jaws to the running simulation's SceneGraph context, visible to
    the camera from then on as background (class 0). ``source_id``: the station's clip source."""
    instance = GeometryInstance(X_WT, Box(*CLIP_SIZE_M), name)
    geometry_id = scene_graph.RegisterGeometry(scene_graph_context, source_id, scene_graph.world_frame_id(),
                                               instance)
    perception = PerceptionProperties()
    perception.AddProperty("label", "id", RenderLabel(CLASS_RENDER_LABEL_OFFSET + BACKGROUND))
    perception.AddProperty("phong", "diffuse", Rgba(0.75, 0.75, 0.8, 1.0))
    scene_graph.AssignRole(scene_graph_context, source_id, geometry_id, perception)
    illustration = IllustrationProperties()
    illustration.AddProperty("phong", "diffuse", Rgba(0.75, 0.75, 0.8, 1.0))
    scene_graph.AssignRole(scene_graph_context, source_id, geometry_id, illustration)
    return geometry_id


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
        print(f"{c['vessel']:<14} {c['index']:>4} {('ok' if c['success'] else 'FAIL'):>8} {lat:>10} {ang:>9} "
              f"{rcm:>10} {c['reacquisitions']:>6}  {c.get('note', '')}", file=stream)
    print(f"clips succeeded: {report['success_count']} / {report['clip_count']}   "
          f"sim {report['sim_s']:.1f} s in {report['wall_s']:.1f} s wall", file=stream)


def _num(x, scale=1.0):
    return None if x is None or not np.isfinite(x) else float(x) * scale


def RunProcedure(scenario: Scenario, *, out_dir: str | Path | None = None, meshcat=None, phantom=None,
                 operator=None, quiet: bool = False, chunk_s: float = 0.05) -> dict:
    """Simulates the whole procedure until the gate is done (or simulation_duration) and reports.

    Writes report.json, log.mcap and replay.html to out_dir (when given). Returns the report dict
    (architecture.md keys plus "status" and per-clip "note").
    """
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    log_path = out / "log.mcap" if out is not None else None
    record_html = out is not None
    if meshcat is None and record_html:
        from pydrake.geometry import StartMeshcat

        meshcat = StartMeshcat()
    wall_start = time.perf_counter()
    built = MakeClipPositioningDiagram(scenario, meshcat=meshcat, phantom=phantom, log_path=log_path,
                                       operator=operator)
    parts = built.parts
    centrelines = _centrelines_W(parts.phantom, scenario)
    simulator = Simulator(built.diagram)
    root = simulator.get_mutable_context()
    plant_context = parts.plant.GetMyContextFromRoot(root)
    gate_context = built.gate.GetMyContextFromRoot(root)
    sg_context = parts.scene_graph.GetMyMutableContextFromRoot(root)
    ctrl_port = built.controller.GetOutputPort("status")
    ctrl_context = built.controller.GetMyContextFromRoot(root)
    tip = parts.plant.GetFrameByName("clip_tip")
    if meshcat is not None and record_html:
        meshcat.StartRecording(set_visualizations_while_recording=False)
    evaluations: dict[tuple, dict] = {}
    rcm_max: dict[str, float] = {}
    seen_events = 0
    status = "completed"
    drawn_capture = -1
    try:
        simulator.Initialize()
        while not built.gate.is_done(gate_context) and root.get_time() < scenario.simulation_duration:
            simulator.AdvanceTo(root.get_time() + chunk_s)
            ctrl = ctrl_port.Eval(ctrl_context)
            if ctrl.get("plan_id"):
                key = ctrl["plan_id"]
                measured = [float(ctrl.get(k)) for k in ("max_rcm_error_m", "rcm_error_measured_m")
                            if ctrl.get(k) is not None and np.isfinite(ctrl.get(k))]
                if measured:
                    rcm_max[key] = max([rcm_max.get(key, 0.0)] + measured)
            events = built.gate.GetOutputPort("events").Eval(gate_context)
            for event in events[seen_events:]:
                if event["type"] == "close":
                    X_WT = parts.plant.CalcRelativeTransform(plant_context, parts.plant.world_frame(), tip)
                    result = evaluate_clip(X_WT, centrelines[event["vessel"]])
                    record = next(r for r in built.gate.records(gate_context)
                                  if (r.vessel, r.index) == (event["vessel"], event["index"]))
                    result.update(_diagnose(record.target, X_WT, centrelines[event["vessel"]]))
                    if record.X_WT_planned is not None:
                        result["tracking_error_m"] = float(np.linalg.norm(
                            X_WT.translation() - record.X_WT_planned.translation()))
                    evaluations[(event["vessel"], event["index"])] = result
                    PlaceClip(parts.scene_graph, sg_context, parts.clip_source_id, X_WT,
                              f"clip_{event['vessel']}_{event['index']}")
                    if meshcat is not None:
                        from lapclip.systems.viz.meshcat_draw import draw_clip

                        draw_clip(meshcat, f"clips/{event['vessel']}_{event['index']}", X_WT)
                    if not quiet:
                        print(f"[{root.get_time():7.2f} s] clip on {event['vessel']} {event['index']}: "
                              f"lateral {result['lateral_error_m'] * 1e3:.3f} mm, "
                              f"{'ok' if result['success'] else 'FAIL ' + result['reason']}", flush=True)
                elif event["type"] in ("capture", "approve", "plan", "clip_failed", "fault", "done") and not quiet:
                    extra = event.get("reason") or event.get("plan_id") or ""
                    print(f"[{root.get_time():7.2f} s] {event['type']:<8} "
                          f"{event.get('vessel', '')} {event.get('index', '')} {extra}", flush=True)
            seen_events = len(events)
            if meshcat is not None:
                drawn_capture = _draw_perception(meshcat, built, root, drawn_capture)
        if not built.gate.is_done(gate_context):
            status = f"stopped at simulation_duration {scenario.simulation_duration} s"
    except KeyboardInterrupt:
        status = "interrupted"
    except Exception as e:  # A fault anywhere: the robot holds (the simulation stops), the report says why.
        status = f"fault: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    finally:
        if built.logger is not None:
            try:  # A last publish so the log holds the final events and statuses.
                built.diagram.ForcedPublish(root)
            except Exception:
                pass
            built.logger.close()
    report = _make_report(built, gate_context, evaluations, rcm_max, scenario, status,
                          sim_s=root.get_time(), wall_s=time.perf_counter() - wall_start)
    if out is not None:
        (out / "report.json").write_text(json.dumps(report, indent=2))
        if meshcat is not None and record_html:
            meshcat.StopRecording()
            meshcat.PublishRecording()
            (out / "replay.html").write_text(meshcat.StaticHtml())
    if not quiet:
        _print_table(report)
        if status != "completed":
            print(f"procedure ended early: {status}")
    return report


def _draw_perception(meshcat, built, root, drawn_capture: int) -> int:
    """Draws the latest cloud (coloured by predicted class), splines, targets and the current plan."""
    try:
        from lapclip.systems.viz import meshcat_draw as draw
    except ImportError:
        return drawn_capture
    seg = built.segmenter.GetOutputPort("segmentation").Eval(built.segmenter.GetMyContextFromRoot(root))
    loc = built.localizer.GetOutputPort("localization").Eval(built.localizer.GetMyContextFromRoot(root))
    if seg.capture_id == drawn_capture or loc.capture_id != seg.capture_id or not len(seg.points):
        return drawn_capture
    points_W = seg.X_WC.multiply(np.asarray(seg.points, float).T).T
    draw.draw_cloud(meshcat, "perception/cloud", points_W, seg.labels)
    if hasattr(draw, "draw_splines"):
        draw.draw_splines(meshcat, "perception/splines", loc.splines_W)
    if hasattr(draw, "draw_targets"):
        draw.draw_targets(meshcat, "perception/targets", loc.targets)
    plan = built.gate.GetOutputPort("plan").Eval(built.gate.GetMyContextFromRoot(root))
    if plan is not None and hasattr(draw, "draw_plan"):
        draw.draw_plan(meshcat, f"plans/{plan.plan_id}", plan)
    return seg.capture_id


def _diagnose(target, X_WT: RigidTransform, centreline_W: np.ndarray) -> dict:
    """Splits a clip's error: localization (target vs true centreline) and tracking (tip vs target)."""
    if target is None or not np.all(np.isfinite(target.p_W)):
        return {}
    dense = _densify(centreline_W)
    return {"target_error_m": float(np.min(np.linalg.norm(dense - target.p_W, axis=1))),
            "tip_error_m": float(np.linalg.norm(X_WT.translation() - target.p_W))}


def _densify(polyline: np.ndarray, step: float = 1e-4) -> np.ndarray:
    out = [polyline[:1]]
    for a, b in zip(polyline[:-1], polyline[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
    return np.vstack(out)


def _make_report(built, gate_context, evaluations, rcm_max, scenario, status, *, sim_s, wall_s) -> dict:
    clips = []
    for record in built.gate.records(gate_context):
        ev = evaluations.get((record.vessel, record.index))
        # Over every motion of this clip: its approach/insert plan and its retraction.
        tag = f"-{record.vessel}-{record.index}-"
        rcm_values = [v for pid, v in rcm_max.items() if tag in pid]
        rcm = max(rcm_values) if rcm_values else None
        clips.append({
            "vessel": record.vessel, "index": int(record.index),
            "success": bool(ev and ev["success"]),
            "lateral_error_mm": _num(ev["lateral_error_m"], 1e3) if ev else None,
            "angle_error_deg": _num(ev["angle_error_deg"]) if ev else None,
            "rcm_max_error_mm": _num(rcm, 1e3),
            "reacquisitions": int(record.reacquisitions),
            "target_error_mm": _num(ev.get("target_error_m"), 1e3) if ev else None,
            "tip_error_mm": _num(ev.get("tip_error_m"), 1e3) if ev else None,
            "tracking_error_mm": _num(ev.get("tracking_error_m"), 1e3) if ev else None,
            "note": record.reason or (ev["reason"] if ev else record.status),
        })
    return {"clips": clips, "success_count": int(sum(c["success"] for c in clips)),
            "clip_count": len(clips), "wall_s": float(wall_s), "sim_s": float(sim_s),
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
    summary = {
        "phantom_seeds": [r["phantom_seed"] for r in reports],
        "success_count": sum(r["success_count"] for r in reports),
        "clip_count": sum(r["clip_count"] for r in reports),
        "reacquisitions": sum(c["reacquisitions"] for r in reports for c in r["clips"]),
        "lateral_errors_mm": [c["lateral_error_mm"] for r in reports for c in r["clips"]],
        "wall_s": sum(r["wall_s"] for r in reports), "sim_s": sum(r["sim_s"] for r in reports),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"over {n_phantoms} phantoms: {summary['success_count']} / {summary['clip_count']} clips, "
          f"{summary['reacquisitions']} re-acquisitions")
    return summary
