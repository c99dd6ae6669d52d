"""The operator's screen: a Meshcat page in the browser (``operator: {kind: meshcat}``; docs/architecture.md,
"The diagram").

The page shows what the diagram's MeshcatPerception draws (the cloud coloured by predicted class, the
fitted splines, the three targets per vessel) and, from this operator, the current target highlighted
with its vessel and index, and for a plan under review its tip path and the shaft through the trocar
before anything moves. Controls are Drake's own Meshcat buttons and slider:

    Approve target | Adjust along vessel (mm) [slider] + Apply adjustment | Re-acquire |
    Swap duct/artery | Skip clip | Approve plan | Close clip | Abort (hold)

A status line (a control labelled "Status: ...") says what the gate is waiting for and why it last
refused. Each question takes only clicks made after it was asked (a click made earlier answers
nothing), and "Approve plan" approves exactly the plan id on the screen, so nothing moves without the
approve click for that plan; "Abort" ends the procedure with the arm holding.

The operator never blocks the simulation: while no button was clicked it answers None ("not yet") and
the gate asks again at its next update, the controller holding position. Run it at wall-clock rate
(``lapclip simulate --operator meshcat`` does).
"""

from __future__ import annotations

import numpy as np

from lapclip.systems.operator.config import OperatorConfig
from lapclip.systems.operator.decision import Decision, clip_order, next_in_order
from lapclip.systems.rcm.cloud_clearance import clearance_text
from lapclip.systems.types import ClipTarget, Plan

BUTTONS = {
    "approve_target": "Approve target",
    "apply_adjust": "Apply adjustment",
    "reacquire": "Re-acquire",
    "swap": "Swap duct/artery",
    "skip": "Skip clip",
    "approve_plan": "Approve plan",
    "close": "Close clip",
    "abort": "Abort (hold)",
}
ADJUST_SLIDER = "Adjust along vessel (mm)"
STATUS_PREFIX = "Status: "
NAMES = {"cystic_duct": "duct", "cystic_artery": "artery"}


class MeshcatOperator:
    """Answers the gate's questions from clicks in the Meshcat page (see the module docstring).

    Args:
        meshcat: the pydrake Meshcat the page is served by.
        config: OperatorConfig (clip order, max_clips, as for the scripted operator).
        p_WR: the trocar point (for the shaft drawn through it in the plan preview), m.
    """

    def __init__(self, meshcat, config: OperatorConfig | None = None, p_WR=None):
        self.meshcat = meshcat
        self.config = config or OperatorConfig()
        self._order = clip_order(self.config)
        self._p_WR = None if p_WR is None else np.asarray(p_WR, float)
        for label in BUTTONS.values():
            meshcat.AddButton(label)
        meshcat.AddSlider(ADJUST_SLIDER, -10.0, 10.0, 0.5, 0.0)
        self._seen = {k: 0 for k in BUTTONS}
        self._question = None
        self._status = ""
        self.last_refusal = ""
        self.set_status("waiting for the first capture")

    # -- the page -------------------------------------------------------------------------------

    def set_status(self, text: str) -> None:
        """The status line: what the gate waits for (and the last refusal)."""
        full = STATUS_PREFIX + text + (f" | last refusal: {self.last_refusal}" if self.last_refusal else "")
        if full == self._status:
            return
        if self._status:
            self.meshcat.DeleteButton(self._status)
        self.meshcat.AddButton(full)
        self._status = full

    @property
    def status(self) -> str:
        return self._status

    def _ask(self, key, text: str) -> None:
        """A new question: earlier clicks answer nothing."""
        if key != self._question:
            self._question = key
            for name, label in BUTTONS.items():
                self._seen[name] = self.meshcat.GetButtonClicks(label)
            self.set_status(text)

    def _clicked(self, name: str) -> bool:
        n = self.meshcat.GetButtonClicks(BUTTONS[name])
        if n > self._seen[name]:
            self._seen[name] = n
            return True
        return False

    def _highlight(self, target: ClipTarget) -> None:
        from pydrake.geometry import Rgba, Sphere
        from pydrake.math import RigidTransform

        path = "operator/current_target"
        if not target.found or not np.all(np.isfinite(target.p_W)):
            self.meshcat.Delete(path)
            return
        self.meshcat.SetObject(path, Sphere(0.003), Rgba(1.0, 0.9, 0.1, 0.8))
        self.meshcat.SetTransform(path, RigidTransform(np.asarray(target.p_W, float)))

    def _preview(self, plan: Plan) -> None:
        from pydrake.geometry import Rgba

        from lapclip.systems.viz.meshcat_draw import draw_plan

        draw_plan(self.meshcat, "operator/plan_preview", plan)
        R = np.asarray(plan.R_WT, float)
        p = np.asarray(plan.p_WT, float)
        if len(p) and np.all(np.isfinite(p[-1])):
            z = R[-1][:, 2]  # the shaft axis at the end of the motion, out of the tip
            back = p[-1] - 0.30 * z
            if self._p_WR is not None:  # through the trocar and 5 cm beyond it
                d = self._p_WR - p[-1]
                back = self._p_WR + 0.05 * d / max(np.linalg.norm(d), 1e-9)
            self.meshcat.SetLine("operator/plan_preview/shaft", np.stack([p[-1], back], 1), 6.0,
                                 Rgba(0.2, 0.6, 1.0, 1.0))
        where = plan.verification.get("min_clearance_p_W")
        if where is not None:  # where along the plan the shaft comes closest to what the camera saw
            from pydrake.geometry import Sphere
            from pydrake.math import RigidTransform

            self.meshcat.SetObject("operator/plan_preview/closest", Sphere(0.002), Rgba(1.0, 0.2, 0.2, 0.9))
            self.meshcat.SetTransform("operator/plan_preview/closest", RigidTransform(np.asarray(where, float)))

    # -- the gate's questions -----------------------------------------------------------------------

    @property
    def order(self):
        return list(self._order)

    def choose_next(self, remaining, localization):
        return next_in_order(self._order, remaining)

    def review_target(self, target: ClipTarget, localization) -> Decision | None:
        who = f"{NAMES.get(target.vessel, target.vessel)} clip {target.index}"
        key = ("target", target.vessel, target.index, tuple(np.round(np.nan_to_num(target.p_W), 6)),
               getattr(localization, "capture_id", -1))
        if target.found:
            self._ask(key, f"target of the {who}: approve, adjust (slider, then Apply), re-acquire, swap, "
                           "skip or abort")
        else:
            self._ask(key, f"no spline for the {who}: re-acquire, swap, skip or abort")
        self._highlight(target)
        if self._clicked("abort"):
            return Decision("abort", note="operator aborted (Meshcat)")
        if self._clicked("approve_target"):
            if not target.found:
                self.last_refusal = f"cannot approve the {who}: no spline"
                self.set_status(f"no spline for the {who}: re-acquire, swap, skip or abort")
                return None
            return Decision("approve", note="approved in Meshcat")
        if self._clicked("apply_adjust"):
            mm = float(self.meshcat.GetSliderValue(ADJUST_SLIDER))
            self.meshcat.SetSliderValue(ADJUST_SLIDER, 0.0)
            if target.found and mm != 0.0:
                return Decision("adjust", shift_m=mm * 1e-3, note=f"adjusted {mm:+.1f} mm in Meshcat")
        for name in ("reacquire", "swap", "skip"):
            if self._clicked(name):
                return Decision(name, note=f"{name} in Meshcat")
        return None

    def review_plan(self, plan: Plan) -> Decision | None:
        verb = "retraction" if plan.plan_id.startswith("retract") else "motion"
        if not plan.ok:
            self.last_refusal = f"plan {plan.plan_id} failed verification: {plan.reason}"
            self._ask(("plan", plan.plan_id), f"the {verb} could not be verified: skip, re-acquire or abort")
        else:
            clear = clearance_text(plan.verification)
            self._ask(("plan", plan.plan_id), f"{verb} {plan.plan_id} ({plan.duration_s:.1f} s"
                                              + (f", {clear}" if clear else "") + ") previewed: "
                                              "Approve plan, re-acquire, skip or abort")
        self._preview(plan)
        if self._clicked("abort"):
            return Decision("abort", note="operator aborted (Meshcat)")
        if self._clicked("approve_plan"):
            if plan.ok:
                self.meshcat.Delete("operator/plan_preview")
                self.set_status(f"executing {plan.plan_id}")
                return Decision("approve", plan_id=plan.plan_id, note="approved in Meshcat")
            self.set_status(f"the {verb} could not be verified: skip, re-acquire or abort")
        for name in ("reacquire", "skip"):
            if self._clicked(name):
                return Decision(name, note=f"{name} in Meshcat")
        return None

    def close_clip(self, target: ClipTarget) -> bool | None:
        who = f"{NAMES.get(target.vessel, target.vessel)} clip {target.index}"
        self._ask(("close", target.vessel, target.index), f"the jaws are at the {who}: Close clip or skip")
        if self._clicked("close"):
            self.set_status(f"clip closed on the {who}; planning the retraction")
            return True
        if self._clicked("skip") or self._clicked("abort"):
            return False
        return None
