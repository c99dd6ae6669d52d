"""What the operator gate asks of the tool registration: the target correction and the last-millimetre check.

The gate's pure core (systems/operator/gate_core.py) calls a :class:`ToolCheck` at three points of a clip:

1. approving a target: with ``correct_camera`` the target was localized with the corrected camera pose and
   :meth:`ToolCheck.before_planning` records what that moved it ("tool_correction"); with ``correct_target``
   it corrects the target by the shaft seen in the capture the target came from;
2. approving the clip plan: :meth:`ToolCheck.waypoint_plan` gives the plan up to the end of the align phase
   (the waypoint, 23 mm short of the target along the shaft), so the arm stops there (``final_check``);
3. at the waypoint, after a capture: :meth:`ToolCheck.at_waypoint` corrects the insertion by the offset
   between the shaft and the target measured in the one camera frame; a change above
   ``max_final_correction_m`` is refused with the reason, and the plan keeps its target.

Each records the gate's event through the callback it is given (types.GateEvent: ``ok`` applied,
``reason``, ``correction_mm`` (3,) in W, ``change_mm``).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.calibration.config import CalibrationConfig
from lapclip.systems.calibration.registration import ToolObservation, correct_target
from lapclip.systems.types import ClipTarget, Plan


def _event_fields(fields: dict) -> dict:
    out = dict(ok=bool(fields.get("applied", False)), reason=fields.get("reason", ""))
    if "correction_mm" in fields:
        out.update(correction_mm=tuple(round(float(v), 4) for v in fields["correction_mm"]),
                   change_mm=round(float(fields["change_mm"]), 4))
    return out


def camera_fields(obs: ToolObservation, p_W: np.ndarray) -> dict:
    """The "tool_correction" event of a target localized with the corrected camera pose: ``correction_mm``
    (3,) in W, how far the correction moved the target at p_W (3,) from where the believed pose put it;
    ``note``: the joint estimate's views, observed directions and residual."""
    corr = obs.camera
    X_used = obs.X_WC_used if obs.X_WC_used is not None else obs.X_WC
    X_b = corr.X_WC_believed
    p = np.asarray(p_W, float).reshape(3)
    d = p - X_b.multiply(X_used.inverse().multiply(p))
    move, angle = corr.size(X_b)
    views = f"{corr.n_views} view{'s' if corr.n_views != 1 else ''}"
    note = (f"camera pose corrected from {views} ({corr.n_rejected} left out): {move * 1e3:.2f} mm, "
            f"{np.degrees(angle):.3f} deg at the tool; {corr.n_observed} of 6 directions observed; residual "
            f"{corr.residual_m * 1e3:.3f} mm")
    return dict(ok=True, reason="", correction_mm=tuple(round(float(v) * 1e3, 4) for v in d),
                change_mm=round(float(np.linalg.norm(d)) * 1e3, 4), note=note)


def waypoint_plan(plan: Plan) -> Plan | None:
    """The plan's samples up to the start of its insertion (at rest there: each phase starts and ends at
    rest), with its own id ``<plan_id>/waypoint``; None when the plan has no insertion after other phases."""
    phase = np.asarray(plan.phase)
    ins = np.flatnonzero(phase == "insert")
    if len(ins) == 0 or ins[0] < 1:
        return None
    k = int(ins[0])  # the insertion's first sample is the align phase's last pose
    t = np.asarray(plan.t_s, float)[:k + 1]
    return dataclasses.replace(plan, plan_id=f"{plan.plan_id}/waypoint", t_s=t, q=np.asarray(plan.q)[:k + 1],
                               p_WT=np.asarray(plan.p_WT)[:k + 1], R_WT=np.asarray(plan.R_WT)[:k + 1],
                               phase=np.concatenate((phase[:k], phase[k - 1:k])), duration_s=float(t[-1]),
                               t_insert_end_s=float(t[-1]))


class ToolCheck:
    """The gate's hooks (see the module docstring). Args: config: CalibrationConfig."""

    def __init__(self, config: CalibrationConfig | None = None):
        self.config = config or CalibrationConfig()

    @property
    def final_check(self) -> bool:
        return bool(self.config.final_check)

    def before_planning(self, target: ClipTarget, obs: ToolObservation | None, request: int,
                        event=None) -> RigidTransform:
        """The pose to plan to: ``target`` corrected by ``obs`` when it answers capture ``request`` (the one
        the target was localized in); ``event(type, **fields)`` records a "tool_correction" when on."""
        if self.config.correct_camera:
            if event is not None and obs is not None and obs.request == request and target.found \
                    and target.X_WT is not None and getattr(obs, "camera", None) is not None:
                event("tool_correction", **camera_fields(obs, target.X_WT.translation()))
            return target.X_WT
        if not self.config.correct_target or not target.found or target.X_WT is None:
            return target.X_WT
        if obs is None or obs.request != request:
            X, fields = target.X_WT, dict(reason="no registration of the target's capture")
        else:
            X, fields = correct_target(target.X_WT, obs, self.config, max_m=self.config.max_target_correction_m)
        if event is not None:
            event("tool_correction", **_event_fields(fields))
        return X

    def waypoint_plan(self, plan: Plan) -> Plan | None:
        """The approved clip plan cut at the waypoint (None: run the whole plan; the check is off)."""
        return waypoint_plan(plan) if self.final_check and plan.ok else None

    def annotate(self, plan: Plan, events) -> Plan:
        """The insertion's plan with the last-millimetre check's verdict in ``verification["final_check"]``
        (a line for the operator's review, from the newest "final_check" of ``events``, and the camera
        correction the clip's target was placed with, from its "tool_correction")."""
        e = next((e for e in reversed(events) if e.type == "final_check"), None)
        if e is None or plan is None:
            return plan
        text = (f"last-millimetre check: target moved {e.change_mm:.2f} mm" if e.ok
                else f"last-millimetre check not applied: {e.reason}")
        cam = next((c for c in reversed(events) if c.type == "tool_correction" and c.note
                    and (c.vessel, c.index) == (e.vessel, e.index)), None)
        if cam is not None:  # the camera correction the target was placed with (correct_camera)
            text += f"; {cam.note}, target moved {cam.change_mm:.2f} mm"
        return dataclasses.replace(plan, verification={**(plan.verification or {}), "final_check": text})

    def at_waypoint(self, X_WT: RigidTransform, X_WT_planned: RigidTransform, obs: ToolObservation,
                    event=None) -> RigidTransform:
        """The insertion's pose: the perceived target ``X_WT`` corrected by the shaft's offset seen at the
        waypoint, if that moves the planned pose ``X_WT_planned`` by at most max_final_correction_m; else
        the planned pose, refused with the reason (``event(type, **fields)`` records a "final_check")."""
        X, fields = correct_target(X_WT, obs, self.config, max_m=self.config.max_final_correction_m,
                                   X_WT_from=X_WT_planned)
        if event is not None:
            event("final_check", **_event_fields(fields))
        return X
