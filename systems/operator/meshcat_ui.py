"""The operator's screen: a Meshcat page in the browser (``operator: {kind: meshcat}``; docs/architecture.md,
"The diagram").

The page shows what the diagram's MeshcatPerception draws (the cloud coloured by predicted class, the
fitted splines, the three targets per vessel, the current target marked, the plan the controller runs) and,
from this operator, for a plan under review its tip path and the shaft through the trocar before anything
moves. Controls are Drake's own Meshcat buttons and slider:

    STOP (hold now) | Approve target | Adjust along vessel (mm) [slider] + Apply adjustment | Re-acquire |
    Swap duct/artery | Skip clip | Approve plan | Close clip | Retract (after STOP) | Abort (hold)

A status line (a control labelled "Status: ...") says what the gate is waiting for and why it last
refused. Each question takes only clicks made after it was asked (a click made earlier answers
nothing), and "Approve plan" approves exactly the plan id on the screen, so nothing moves without the
approve click for that plan. "Abort" ends the procedure with the arm holding, whenever it is clicked: at a
question it answers it; during a motion (or while the gate waits for a capture or a plan) it presses STOP
first, so the arm holds at once, and then ends. "STOP" presses the run's StopSwitch (the controller holds
the measured position within one control period); the page then offers "Retract (after STOP)" (back out
along the approach, after the retraction's plan review) or "Abort". The buttons are read at every gate
update (``observe``), so a click acts within one gate period of reaching the server.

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
    "stop": "STOP (hold now)",
    "approve_target": "Approve target",
    "apply_adjust": "Apply adjustment",
    "reacquire": "Re-acquire",
    "swap": "Swap duct/artery",
    "skip": "Skip clip",
    "approve_plan": "Approve plan",
    "close": "Close clip",
    "retract": "Retract (after STOP)",
    "abort": "Abort (hold)",
}
# Clicks on these are never stale: each one acts whenever it comes (the others answer only the question asked).
ALWAYS = ("stop", "abort")
# Gate modes in which no question is asked and the arm may move or wait: an Abort click there presses STOP.
UNASKED_MODES = ("execute", "retract", "final_check", "planning", "planning_retract", "capture",
                 "wait_localization")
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

    by = "meshcat"

    def __init__(self, meshcat, config: OperatorConfig | None = None, p_WR=None):
        self.meshcat = meshcat
        self._switch = None
        self._abort = False  # an Abort click not yet answered
        self._previewed = ""  # the plan id drawn in the preview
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
                if name not in ALWAYS:
                    self._seen[name] = self.meshcat.GetButtonClicks(label)
            self.set_status(text)

    def _clicked(self, name: str) -> bool:
        n = self.meshcat.GetButtonClicks(BUTTONS[name])
        if n > self._seen[name]:
            self._seen[name] = n
            return True
        return False

    def _aborted(self) -> bool:
        """An Abort click since the last answer (kept until a question answers it)."""
        self._abort = self._clicked("abort") or self._abort
        return self._abort

    def _abort_decision(self) -> Decision:
        self._abort = False
        return Decision("abort", note="operator aborted (Meshcat)", by=self.by)

    # -- STOP --------------------------------------------------------------------------------------

    def attach_stop(self, switch) -> None:
        self._switch = switch

    def observe(self, state, t: float) -> None:
        """Every gate update: STOP clicks press the switch; an Abort click where no question is asked
        (a motion, a capture, planning) presses it too, and the next question (after_stop) ends."""
        stop = self._clicked("stop")
        if state.mode in UNASKED_MODES and self._aborted():
            stop = True  # without a switch the abort waits for the next question
        if stop and self._switch is not None:
            self._switch.press(self.by)

    def after_stop(self, text: str) -> Decision | None:
        self._ask(("stopped", text), text)
        if self._aborted():
            return self._abort_decision()
        if self._clicked("retract"):
            self.set_status("retracting after STOP: planning the retraction")
            return Decision("retract", note="retract in Meshcat", by=self.by)
        return None

    def _preview(self, plan: Plan) -> None:
        """Draws the plan under review once per plan id (asked again at every update, drawn once)."""
        from pydrake.geometry import Rgba

        from lapclip.systems.viz.meshcat_draw import draw_plan, draw_tube

        if plan.plan_id == self._previewed and self.meshcat.HasPath("operator/plan_preview"):
            return
        self._previewed = plan.plan_id
        self.meshcat.Delete("operator/plan_preview")
        draw_plan(self.meshcat, "operator/plan_preview", plan)
        R = np.asarray(plan.R_WT, float)
        p = np.asarray(plan.p_WT, float)
        if len(p) and np.all(np.isfinite(p[-1])):
            z = R[-1][:, 2]  # the shaft axis at the end of the motion, out of the tip
            back = p[-1] - 0.30 * z
            if self._p_WR is not None:  # through the trocar and 5 cm beyond it
                d = self._p_WR - p[-1]
                back = self._p_WR + 0.05 * d / max(np.linalg.norm(d), 1e-9)
            draw_tube(self.meshcat, "operator/plan_preview/shaft", np.stack([p[-1], back]), radius=0.0025,
                      rgba=Rgba(0.2, 0.6, 1.0, 0.5))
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
        if self._aborted():
            return self._abort_decision()
        if self._clicked("approve_target"):
            if not target.found:
                self.last_refusal = f"cannot approve the {who}: no spline"
                self.set_status(f"no spline for the {who}: re-acquire, swap, skip or abort")
                return None
            return Decision("approve", note="approved in Meshcat", by=self.by)
        if self._clicked("apply_adjust"):
            mm = float(self.meshcat.GetSliderValue(ADJUST_SLIDER))
            self.meshcat.SetSliderValue(ADJUST_SLIDER, 0.0)
            if target.found and mm != 0.0:
                return Decision("adjust", shift_m=mm * 1e-3, note=f"adjusted {mm:+.1f} mm in Meshcat", by=self.by)
        for name in ("reacquire", "swap", "skip"):
            if self._clicked(name):
                return Decision(name, note=f"{name} in Meshcat", by=self.by)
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
        if self._aborted():
            self.meshcat.Delete("operator/plan_preview")
            return self._abort_decision()
        if self._clicked("approve_plan"):
            if plan.ok:
                self.meshcat.Delete("operator/plan_preview")
                self.set_status(f"executing {plan.plan_id}")
                return Decision("approve", plan_id=plan.plan_id, note="approved in Meshcat", by=self.by)
            self.set_status(f"the {verb} could not be verified: skip, re-acquire or abort")
        for name in ("reacquire", "skip"):
            if self._clicked(name):
                self.meshcat.Delete("operator/plan_preview")  # a skipped plan's drawing goes
                return Decision(name, note=f"{name} in Meshcat", by=self.by)
        return None

    def close_clip(self, target: ClipTarget) -> bool | Decision | None:
        who = f"{NAMES.get(target.vessel, target.vessel)} clip {target.index}"
        self._ask(("close", target.vessel, target.index), f"the jaws are at the {who}: Close clip, skip or abort")
        if self._aborted():  # ends here, the jaws holding at the vessel (no retraction runs after it)
            return self._abort_decision()
        if self._clicked("close"):
            self.set_status(f"clip closed on the {who}; planning the retraction")
            return True
        if self._clicked("skip"):
            return False
        return None
