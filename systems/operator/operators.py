"""Operators: who decides at the gate. Pluggable; the gate asks, the operator answers.

The gate (gate.py; docs/architecture.md, "The diagram") asks four kinds of questions:
- ``choose_next(remaining, localization)``: which clip next ("vessel", index), or None to finish;
- ``review_target(target, localization)``: a Decision on the proposed clip target (approve it as is,
  adjust it along its spline, re-acquire, skip the clip, abort, or swap the duct/artery identity of
  the localization: perception's identity of two identical tubes is a convention, the operator's is
  what counts; the swap holds for the rest of the run until swapped back);
- ``review_plan(plan)``: a Decision on a planned motion (approve by its plan id, re-acquire, skip, abort);
- ``close_clip(target)``: True to close the clip once the tip has reached the target (or a Decision:
  "abort" ends the procedure there, "skip" declines);
- ``after_stop(text)``: after a STOP (the arm holds), Decision("retract") (back out along the approach,
  after the retraction's plan review) or Decision("abort") (end); None: not yet.

Optional: ``attach_stop(switch)`` (the gate's builder hands over the run's StopSwitch; the operator presses
it with its own name), ``observe(state, t)`` (the gate's new GateState after every update; cheap, never
raising) and ``by`` (the client name its Decisions carry: "scripted", "terminal", "meshcat").

``ScriptedOperator`` answers from the scenario (the default in simulation), re-acquiring when a vessel's
spline is missing, as the paper's operator did; for tests it presses STOP at a sim time or a fraction of a
motion. ``TerminalOperator`` prompts on stdin.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from lapclip.systems.operator.config import OperatorConfig
from lapclip.systems.operator.decision import ACTIONS, Decision, clip_order, default_order, next_in_order, parse_order
from lapclip.systems.rcm.cloud_clearance import clearance_text
from lapclip.systems.types import ClipTarget, Localization, Plan

# Decision and the order helpers live in decision.py (shared with the Meshcat operator); they are used from here.
__all__ = ["ACTIONS", "Decision", "MakeOperator", "ScriptedOperator", "TerminalOperator", "clip_order",
           "default_order", "next_in_order", "parse_order"]


def _by(decision, who: str):
    """The Decision with its client name (``by``) set, unless it has one; anything else unchanged."""
    if isinstance(decision, Decision) and not decision.by:
        return dataclasses.replace(decision, by=who)
    return decision


class ScriptedOperator:
    """Answers from the scenario's OperatorConfig: order, adjustments, re-acquire on a missing spline.

    For tests of STOP it presses the attached StopSwitch once (as "scripted"), at whichever comes first of
    ``stop_at_s`` (sim time, s) and ``stop_at_fraction`` (the elapsed fraction of the first clip motion
    it sees executing, 0..1), and answers ``after_stop`` with ``after_stop`` ("retract" or "abort") once
    ``after_stop_delay_s`` of sim time has passed since the press (the arm holding meanwhile).
    """

    by = "scripted"

    def __init__(self, config: OperatorConfig | None = None, *, stop_at_s: float | None = None,
                 stop_at_fraction: float | None = None, after_stop: str = "retract",
                 after_stop_delay_s: float = 0.0):
        if after_stop not in ("retract", "abort"):
            raise ValueError(f"after_stop must be 'retract' or 'abort', got '{after_stop}'")
        for name, value in (("stop_at_s", stop_at_s), ("stop_at_fraction", stop_at_fraction),
                            ("after_stop_delay_s", after_stop_delay_s)):
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {value}")
        self._stop_at_s, self._stop_at_fraction, self._after_stop = stop_at_s, stop_at_fraction, after_stop
        self._switch = None
        self._delay, self._t = float(after_stop_delay_s), 0.0
        self.stop_pressed_at_s: float | None = None  # sim time of the scripted press (None: not pressed)
        self.config = config or OperatorConfig()
        self._order = clip_order(self.config)
        self._adjust = {(a.vessel, a.index): a.shift_m for a in self.config.adjustments}
        self._adjusted: set[tuple[str, int]] = set()
        self._reacquired: dict[tuple[str, int], int] = {}
        self._swap_pending = bool(self.config.swap_identity)

    @property
    def order(self) -> list[tuple[str, int]]:
        return list(self._order)

    def choose_next(self, remaining, localization: Localization | None):
        return next_in_order(self._order, remaining)

    def review_target(self, target: ClipTarget, localization: Localization | None) -> Decision:
        return _by(self._review_target(target, localization), self.by)

    def _review_target(self, target: ClipTarget, localization: Localization | None) -> Decision:
        key = (target.vessel, target.index)
        if self._swap_pending:
            self._swap_pending = False
            return Decision("swap", note="scripted: perception's duct and artery are swapped")
        if not target.found or not np.all(np.isfinite(target.p_W)):
            n = self._reacquired.get(key, 0)
            if n < self.config.max_reacquisitions:
                self._reacquired[key] = n + 1
                return Decision("reacquire", note=f"no spline for {target.vessel}: re-acquiring")
            return Decision("skip", note=f"no spline for {target.vessel} after {n} re-acquisitions")
        shift = self._adjust.get(key, 0.0)
        if shift and key not in self._adjusted:
            self._adjusted.add(key)
            return Decision("adjust", shift_m=float(shift), note=f"scripted shift {shift * 1e3:+.1f} mm")
        return Decision("approve", note="target accepted")

    def review_plan(self, plan: Plan) -> Decision:
        if not plan.ok:
            return Decision("skip", note=f"plan rejected by verification: {plan.reason}", by=self.by)
        return Decision("approve", plan_id=plan.plan_id, note="plan reviewed", by=self.by)

    def close_clip(self, target: ClipTarget) -> bool:
        return True

    def attach_stop(self, switch) -> None:
        self._switch = switch

    def observe(self, state, t: float) -> None:
        """Presses STOP once when its time or the motion's fraction has come (see the class docstring)."""
        self._t = float(t)
        if self._switch is None or self.stop_pressed_at_s is not None:
            return
        due = self._stop_at_s is not None and t >= self._stop_at_s - 1e-9
        plan = getattr(state, "approved", None)
        if self._stop_at_fraction is not None and state.mode == "execute" and plan is not None:
            due = due or (plan.duration_s <= 0 or (t - state.mode_since) / plan.duration_s >= self._stop_at_fraction)
        if due:
            self.stop_pressed_at_s = float(t)
            self._switch.press(self.by)

    def after_stop(self, text: str) -> Decision | None:
        if self._t < (self.stop_pressed_at_s or 0.0) + self._delay - 1e-9:
            return None  # still looking (the arm holds)
        return Decision(self._after_stop, note=f"scripted: {self._after_stop} after STOP", by=self.by)


class TerminalOperator:
    """Prompts on stdin (a person at the console). Blocks the simulation while waiting.

    It reads only at its prompts, so it offers no STOP key during a motion (use Ctrl-C, which ends the run
    with the arm holding, or the robot's emergency stop); after a STOP pressed elsewhere it asks
    "retract / quit".
    """

    by = "terminal"

    def __init__(self, config: OperatorConfig | None = None, stdin=None, stdout=None):
        import sys

        self._in = stdin or sys.stdin
        self._out = stdout or sys.stdout
        self._scripted = ScriptedOperator(config)

    def _discard_typeahead(self) -> None:
        """Drop what was typed before the prompt appeared (it must not answer this question)."""
        try:
            import select
            fd = self._in.fileno()
        except (AttributeError, OSError, ValueError):
            return  # not a real terminal/pipe (tests pass StringIO): nothing buffered ahead
        import os
        try:
            while select.select([fd], [], [], 0.0)[0]:
                if not os.read(fd, 4096):
                    break
        except OSError:
            pass

    def _ask(self, prompt: str, choices: str) -> str:
        self._discard_typeahead()
        while True:
            self._out.write(f"{prompt} [{choices}] ")
            self._out.flush()
            line = self._in.readline()
            if not line:
                return "q"
            answer = line.strip().lower()
            if answer and answer[0] in choices:
                return answer
            self._out.write(f"'{line.strip()}' is not an answer here: type one of {', '.join(choices)}"
                            " and Enter\n")

    @property
    def order(self) -> list[tuple[str, int]]:
        return self._scripted.order

    def choose_next(self, remaining, localization):
        return self._scripted.choose_next(remaining, localization)

    def review_target(self, target: ClipTarget, localization) -> Decision:
        return _by(self._review_target(target, localization), self.by)

    def review_plan(self, plan: Plan) -> Decision:
        return _by(self._review_plan(plan), self.by)

    def _review_target(self, target: ClipTarget, localization) -> Decision:
        p = target.p_W * 1e3
        text = (f"{target.vessel} clip {target.index}: "
                + (f"target at ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm" if target.found else "NO SPLINE")
                + (f" [{'; '.join(target.flags)}]" if target.flags else ""))
        while True:
            answer = self._ask(text + " approve / adjust mm (e.g. 'm -2') / reacquire / skip / "
                               "sWap duct and artery / quit?", "amrswq")
            if answer[0] == "a":
                return Decision("approve") if target.found else Decision("reacquire")
            if answer[0] == "m":
                try:
                    return Decision("adjust", shift_m=float(answer.split()[1]) * 1e-3)
                except (IndexError, ValueError):
                    self._out.write("adjust needs a distance in mm, e.g. 'm -2' or 'm 1.5'\n")
                    continue
            return {"r": Decision("reacquire"), "s": Decision("skip"), "w": Decision("swap")}.get(
                answer[0], Decision("abort"))

    def _review_plan(self, plan: Plan) -> Decision:
        if not plan.ok:
            self._out.write(f"plan {plan.plan_id} failed verification: {plan.reason}\n")
            return Decision("skip")
        v = plan.verification
        clear = clearance_text(v)
        text = (f"plan {plan.plan_id}: {plan.duration_s:.1f} s, max RCM error "
                f"{v.get('max_rcm_error_m', math.nan) * 1e3:.2f} mm" + (f", {clear}" if clear else "")
                + (f", {v['final_check']}" if "final_check" in v else "") + ". approve / reacquire / skip / quit?")
        answer = self._ask(text, "arsq")
        if answer[0] == "a":
            return Decision("approve", plan_id=plan.plan_id)
        return {"r": Decision("reacquire"), "s": Decision("skip")}.get(answer[0], Decision("abort"))

    def close_clip(self, target: ClipTarget) -> bool | Decision:
        answer = self._ask(f"close the clip on {target.vessel} {target.index}? yes / no / quit?", "ynq")[0]
        if answer == "q":
            return Decision("abort", note="quit at the close question", by=self.by)
        return answer == "y"

    def after_stop(self, text: str) -> Decision:
        answer = self._ask(f"{text}. retract / quit?", "rq")[0]
        return Decision("retract" if answer == "r" else "abort", note="after STOP at the terminal", by=self.by)


def MakeOperator(config: OperatorConfig, *, meshcat=None, p_WR=None, stop=None):
    """The operator named by config.kind ("scripted", "terminal", "page": lapclip's operator page, or
    "meshcat": buttons in the Meshcat page, which needs ``meshcat``; ``p_WR`` is the trocar point for the
    plan preview); ``stop``: the run's StopSwitch, handed to the operator's ``attach_stop``."""
    operator = _make_operator(config, meshcat=meshcat, p_WR=p_WR)
    if stop is not None and hasattr(operator, "attach_stop"):
        operator.attach_stop(stop)
    return operator


def _make_operator(config: OperatorConfig, *, meshcat=None, p_WR=None):
    if config.kind == "scripted":
        return ScriptedOperator(config)
    if config.kind == "terminal":
        return TerminalOperator(config)
    if config.kind == "meshcat":
        if meshcat is None:
            raise ValueError("operator kind 'meshcat' needs a Meshcat (lapclip simulate --operator meshcat)")
        from lapclip.systems.operator.meshcat_ui import MeshcatOperator

        return MeshcatOperator(meshcat, config, p_WR=p_WR)
    if config.kind == "page":  # lapclip's operator page (systems/operator/station/): served at the first question
        from lapclip.systems.operator.station.web_operator import WebOperator

        return WebOperator(config, meshcat=meshcat, p_WR=p_WR, autostart=True)
    raise ValueError(f"unknown operator kind '{config.kind}' (scripted, terminal, page or meshcat)")
