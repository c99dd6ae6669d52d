"""The tool registration in the procedure diagram: the shaft in each capture corrects the camera's pose error.

``MakeToolCheck(scenario)`` gives the gate's hooks (systems/calibration/check.py) or None when the scenario's
``calibration`` switches every correction off; ``AddToolRegistration`` adds the ToolRegistration system,
fed by the station's raw cloud, measured joints and believed X_WC and the gate's capture requests, wires its
observation into the gate and (``correct_camera``) its corrected X_WC into the point-cloud source. The
same on the simulated and the real station (nothing from truth).
"""

from __future__ import annotations

import numpy as np

from lapclip.diagrams.scenario import X_WR, Scenario
from lapclip.models.robot import MakePandaPlant
from lapclip.systems.calibration.check import ToolCheck
from lapclip.systems.calibration.system import ToolRegistration


def MakeToolCheck(scenario: Scenario) -> ToolCheck | None:
    """The gate's ToolCheck, or None when ``calibration``'s correct_camera, correct_target and final_check are
    all off."""
    cal = scenario.calibration
    return ToolCheck(cal) if cal.correct_camera or cal.correct_target or cal.final_check else None


def AddToolRegistration(builder, station, gate, scenario: Scenario, source) -> ToolRegistration | None:
    """Wires the point-cloud ``source``'s ``point_cloud``, ``X_WC`` and ``capture_request``: with
    ``calibration.correct_camera`` through ``tool_registration`` (the registered capture, the corrected pose,
    the request forwarded once registered), else straight from the station and the gate; adds the
    registration where MakeToolCheck gives a ToolCheck (see the module docstring). Returns it, or None."""
    registration = None
    if MakeToolCheck(scenario) is not None:
        registration = builder.AddNamedSystem("tool_registration", ToolRegistration(
            MakePandaPlant()[0], scenario.calibration, p_WR=X_WR(scenario).translation()))
        for out, inp in (("camera.point_cloud", "point_cloud"), ("camera.X_WC", "X_WC"),
                         ("panda.position_measured", "panda.position_measured")):
            builder.Connect(station.GetOutputPort(out), registration.GetInputPort(inp))
        builder.Connect(gate.GetOutputPort("capture_request"), registration.GetInputPort("capture_request"))
        builder.Connect(registration.GetOutputPort("observation"), gate.GetInputPort("tool_observation"))
    if registration is not None and scenario.calibration.correct_camera:
        for name in ("point_cloud", "X_WC", "capture_request"):
            builder.Connect(registration.GetOutputPort(name), source.GetInputPort(name))
    else:
        builder.Connect(station.GetOutputPort("camera.point_cloud"), source.GetInputPort("point_cloud"))
        builder.Connect(station.GetOutputPort("camera.X_WC"), source.GetInputPort("X_WC"))
        builder.Connect(gate.GetOutputPort("capture_request"), source.GetInputPort("capture_request"))
    return registration


def clip_corrections_mm(events, record) -> dict:
    """The report's fields of one clip (types.ClipRecord) from the gate's events: ``target_correction_mm``
    (3,) in W of the approved target (with correct_camera: what the corrected camera pose moved it) and
    ``final_check_mm`` (3,) of the last-millimetre check, each None where none was applied, ``final_check``
    ("applied", the refusal's reason, or None where not run) and ``camera_correction`` (the camera pose's
    joint estimate at the target's capture: views, directions observed, residual; None without) and
    ``target_W_mm`` (the target as placed, mm; with the two above, the correction's own error against a
    known camera pose: docs/experiments/calibration.md)."""
    mine = [e for e in events if (e.vessel, e.index) == (record.vessel, record.index)]
    target = [e for e in mine if e.type == "tool_correction"]
    final = [e for e in mine if e.type == "final_check"]

    def applied(es):
        return list(es[-1].correction_mm) if es and es[-1].ok and es[-1].correction_mm is not None else None

    return {"target_correction_mm": applied(target), "final_check_mm": applied(final),
            "final_check": None if not final else ("applied" if final[-1].ok else final[-1].reason),
            "camera_correction": target[-1].note if target and target[-1].note else None,
            "target_W_mm": _target_W_mm(record)}


def _target_W_mm(record) -> list | None:
    """(3,) where the clip's target was, in W as the pipeline placed it (the corrected camera pose), mm."""
    p = getattr(record.target, "p_W", None)
    if p is None or not np.all(np.isfinite(np.asarray(p, float))):
        return None
    return [round(float(v) * 1e3, 4) for v in np.asarray(p, float).reshape(3)]
