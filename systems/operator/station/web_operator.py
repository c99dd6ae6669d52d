"""``WebOperator``: the gate's questions answered from clicks in lapclip's own operator page.

The gate (gate.py) asks; this operator puts the question on the page (station.Station, shared with the
page's server thread through one lock) and answers with the click made on it, or None ("not yet": the gate
asks again at its next update and the arm holds). It never blocks the diagram. Every Decision carries the
page that made it (``Decision.by = "page:<n>@<address>"``), which the gate copies into the events it logs.

With a Meshcat (the page embeds its view) it also highlights the target under review and draws the plan
under review (its tip path and the shaft through the trocar), as the Meshcat operator does.

``start()`` serves the page (server.py) and returns its URL; ``close()`` tells the pages the run has ended
and stops the server. docs/architecture.md, "The operator's station".
"""

from __future__ import annotations

import time

import numpy as np

from lapclip.systems.operator.config import OperatorConfig
from lapclip.systems.operator.decision import Decision, clip_order, next_in_order
from lapclip.systems.operator.station.screen import (
    QUESTION_ACTIONS,
    clip_name,
    is_retraction,
    plan_text,
    target_text,
)
from lapclip.systems.operator.station.station import Station

# Which gate modes each kind of question belongs to: once the gate is in another mode the question is off the page.
_QUESTION_MODES = {"target": ("review_target",), "target_missing": ("review_target",),
                   "plan": ("review_plan",), "plan_failed": ("review_plan",),
                   "retract_plan": ("retract_review",), "retract_failed": ("retract_review",),
                   "close": ("close",), "after_stop": ("stopped",)}


class WebOperator:
    """Answers the gate from the operator's page (see the module docstring).

    Args:
        config: OperatorConfig (clip order and max_clips as for every operator; ``listen``, ``port`` and
            ``allow_remote`` for the page).
        meshcat: the run's Meshcat (embedded in the page; target and plan previews are drawn in it), or None.
        p_WR: the trocar point, for the shaft drawn through it in the plan preview, m.
        limit_s: the run's limit (simulation_duration), s: the page shows the time left before it.
        autostart: serve the page at the gate's first question if ``start`` was not called (MakeOperator's).
    """

    def __init__(self, config: OperatorConfig | None = None, *, meshcat=None, p_WR=None,
                 limit_s: float | None = None, autostart: bool = False):
        self.config = config or OperatorConfig()
        self.autostart = autostart
        self._order = clip_order(self.config)
        self.station = Station(self._order, limit_s=limit_s)
        self.meshcat = meshcat
        self._p_WR = None if p_WR is None else np.asarray(p_WR, float)
        self._switch = None
        self._mode = ""
        self._previewed = ""
        self.server = None
        self.url = ""
        self.token = None
        # The page that made the last answer (close_clip answers a bool, which has no ``by``).
        self.decided_by = ""

    # ---- serving the page ------------------------------------------------------------------------------
    def start(self, *, limit_s: float | None = None, port: int | None = None) -> str:
        """Serves the page (config.listen / port; a token when allow_remote) and returns its URL, the token
        in it where one is required. Idempotent."""
        from lapclip.systems.operator.station.access import page_access
        from lapclip.systems.operator.station.server import PageServer, make_app

        if self.server is not None:
            return self.url
        if limit_s is not None:
            self.station.limit_s = float(limit_s)
        if self.meshcat is not None:
            self.station.meshcat_url = self.meshcat.web_url()
        address, hosts, self.token = page_access(self.config)
        app = make_app(self.station, token=self.token, hosts=hosts)
        self.server = PageServer(app, address, self.config.port if port is None else port)
        self.server.start()
        self.url = self.server.url + (f"/?token={self.token}" if self.token else "/")
        return self.url

    def close(self, text: str = "the run has ended", linger_s: float = 0.5) -> None:
        """Shows the pages that the run ended (``text``), then stops the server."""
        self.station.end(text)
        if self.server is not None:
            time.sleep(linger_s)  # the pages take the final state before the connection closes
            self.server.stop()
            self.server = None

    # ---- the protocol's additions ------------------------------------------------------------------------
    def attach_stop(self, switch) -> None:
        """The run's StopSwitch: the page's STOP button presses it (switch.press("page:<n>@<address>"))."""
        self._switch = switch
        self.station.attach_stop(switch)

    def observe(self, state, t: float) -> None:
        """The gate's state after each step (cheap: stores it; the server thread builds the page from it)."""
        self._mode = getattr(state, "mode", "")
        kind = self.station.question_kind()
        if kind and self._mode not in _QUESTION_MODES.get(kind, ()):
            self.station.clear_question()
        if self._previewed and self._mode not in ("review_plan", "retract_review"):
            self._clear_preview()
        self.station.observe(state, t)

    # ---- the gate's questions ------------------------------------------------------------------------------
    @property
    def order(self):
        return list(self._order)

    def choose_next(self, remaining, localization):
        if self.server is None and self.autostart:  # made by MakeOperator, not served yet: serve it now
            print(f"operator: open {self.start()} in a browser", flush=True)
        return next_in_order(self._order, remaining)

    def _decide(self, click, action: str, done: str, **fields) -> Decision:
        self.decided_by = click.by
        self.station.answered(click, done)
        return Decision(action, by=click.by, note=f"{done} (on the page)", **fields)

    def review_target(self, target, localization) -> Decision | None:
        kind = "target" if target.found and np.all(np.isfinite(target.p_W)) else "target_missing"
        key = ("target", target.vessel, target.index, tuple(np.round(np.nan_to_num(target.p_W), 6)),
               getattr(localization, "capture_id", -1))
        qid = self.station.ask(key, kind, target_text(target), QUESTION_ACTIONS[kind])
        self._highlight(target)
        c = self.station.answer(qid)
        if c is None:
            return None
        who = clip_name(target.vessel, target.index)
        if c.action == "approve_target":
            return self._decide(c, "approve", f"approved the target of {who}")
        if c.action == "adjust":
            return self._decide(c, "adjust", f"adjusted {c.shift_mm:+g} mm", shift_m=c.shift_mm * 1e-3)
        return self._decide(c, c.action, {"reacquire": f"re-acquiring for {who}", "swap": "swapped duct and artery",
                                          "skip": f"skipped {who}",
                                          "abort": "aborted: the procedure ends, the arm holds"}[c.action])

    def review_plan(self, plan) -> Decision | None:
        # (the mode observed is the one before this step: planning_retract when the retraction has just come)
        retract = self._mode in ("retract_review", "planning_retract") or (
            self._mode not in ("review_plan", "planning", "final_check") and is_retraction(plan))
        kind = ("retract_plan" if plan.ok else "retract_failed") if retract else ("plan" if plan.ok else "plan_failed")
        qid = self.station.ask(("plan", plan.plan_id), kind, plan_text(plan), QUESTION_ACTIONS[kind],
                               plan_id=plan.plan_id)
        self._preview(plan)
        c = self.station.answer(qid)
        if c is None:
            return None
        verb = "retraction" if retract else "motion"
        if c.action == "approve_plan":
            self._clear_preview()
            return self._decide(c, "approve", f"approved {verb} {plan.plan_id}: moving", plan_id=plan.plan_id)
        return self._decide(c, c.action, {"reacquire": "re-acquiring", "skip": "skipped the clip",
                                          "abort": "aborted: the procedure ends, the arm holds"}[c.action])

    def close_clip(self, target):
        """True to close; a Decision ("skip": not closed, "abort": end, the jaws holding) carries its page;
        None: not yet."""
        who = clip_name(target.vessel, target.index)
        qid = self.station.ask(("close", target.vessel, target.index), "close",
                               f"the jaws are at {who}: close the clip, or do not close it (the clip is skipped)",
                               QUESTION_ACTIONS["close"])
        c = self.station.answer(qid)
        if c is None:
            return None
        self.decided_by = c.by
        if c.action == "close":
            self.station.answered(c, f"closed the clip on {who}")
            return True
        if c.action == "abort":
            return self._decide(c, "abort", "aborted: the procedure ends, the jaws holding at the vessel")
        return self._decide(c, "skip", f"did not close the clip on {who} (skipped)")

    def after_stop(self, text: str) -> Decision | None:
        """After STOP: back out along the approach (after its plan review) or end the procedure."""
        presses = len(self._switch.presses()) if self._switch is not None else 0
        qid = self.station.ask(("after_stop", presses), "after_stop",
                               text or "STOPPED: retract along the approach (its plan is reviewed first) or end",
                               QUESTION_ACTIONS["after_stop"])
        c = self.station.answer(qid)
        if c is None:
            return None
        if c.action == "retract":
            return self._decide(c, "retract", "retracting: planning the way back along the approach")
        return self._decide(c, "abort", "aborted: the procedure ends, the arm holds")

    # ---- the 3D view ----------------------------------------------------------------------------------------
    def _highlight(self, target) -> None:
        if self.meshcat is None:
            return
        from pydrake.geometry import Rgba, Sphere
        from pydrake.math import RigidTransform

        path = "operator/current_target"
        if not target.found or not np.all(np.isfinite(target.p_W)):
            self.meshcat.Delete(path)
            return
        self.meshcat.SetObject(path, Sphere(0.003), Rgba(1.0, 0.9, 0.1, 0.8))
        self.meshcat.SetTransform(path, RigidTransform(np.asarray(target.p_W, float)))

    def _preview(self, plan) -> None:
        if self.meshcat is None or self._previewed == plan.plan_id:
            return
        from pydrake.geometry import Rgba

        from lapclip.systems.viz.meshcat_draw import draw_plan, draw_tube

        self._previewed = plan.plan_id
        draw_plan(self.meshcat, "operator/plan_preview", plan)
        p = np.asarray(plan.p_WT, float)
        if len(p) and np.all(np.isfinite(p[-1])) and self._p_WR is not None:  # the shaft, through the trocar
            d = self._p_WR - p[-1]
            back = self._p_WR + 0.05 * d / max(np.linalg.norm(d), 1e-9)
            # a tube of the shaft's own radius (a line is one pixel wide in most browsers)
            draw_tube(self.meshcat, "operator/plan_preview/shaft", np.stack([p[-1], back]), radius=0.005,
                      rgba=Rgba(0.2, 0.6, 1.0, 0.6))

    def _clear_preview(self) -> None:
        self._previewed = ""
        if self.meshcat is not None:
            self.meshcat.Delete("operator/plan_preview")


def serve_page(config: OperatorConfig, *, meshcat=None, p_WR=None, limit_s: float | None = None,
               stream=None) -> tuple[WebOperator, object]:
    """Makes the page's operator, serves it and prints its URL once (with the token where one is required).

    Returns (the WebOperator, the Meshcat it embeds: ``meshcat``, or a new one on the page's address)."""
    import sys

    from lapclip.systems.operator.station.access import meshcat_host, start_meshcat

    if meshcat is None:
        meshcat = start_meshcat(meshcat_host(config))
    page = WebOperator(config, meshcat=meshcat, p_WR=p_WR, limit_s=limit_s)
    url = page.start()
    print(f"operator: open {url} in a browser (one page controls; STOP there is a software stop beside the "
          "robot's own emergency stop)" + ("; the token in this URL is printed only here, and the page refuses "
                                           "any client without it" if page.token else ""),
          file=stream or sys.stdout, flush=True)
    return page, meshcat
