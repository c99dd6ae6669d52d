"""``MeshcatPerception``: draws what perception found, from inside the diagram (a publish event).

On every new capture: the cloud coloured by predicted class, the fitted splines and the clip targets,
under ``prefix/capture_<id>`` (default prefix "perception"), the earlier capture hidden; the approved plan's
tip path under "plans/<plan id>" ("/" in an id as "_"), shown while the controller has it (hidden once it
is done, withdrawn or replaced); the gate's current target (optional ``target`` input) marked at
"current_target". The
visibility switches are recorded with their times, so a Meshcat recording (replay.html) shows each drawing
while it was current.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.systems.framework import LeafSystem

from lapclip.systems.types import Localization, Segmentation


class MeshcatPerception(LeafSystem):
    """.. pydrake_system::

        name: MeshcatPerception
        input_ports:
        - segmentation
        - localization
        - plan
        - target
    """

    def __init__(self, meshcat, *, period_s: float = 0.05, prefix: str = "perception"):
        super().__init__()
        self._meshcat = meshcat
        self._prefix = prefix
        self._seg = self.DeclareAbstractInputPort("segmentation", AbstractValue.Make(Segmentation()))
        self._loc = self.DeclareAbstractInputPort("localization", AbstractValue.Make(Localization()))
        self._plan = self.DeclareAbstractInputPort("plan", Value[object](None))
        self._target = self.DeclareAbstractInputPort("target", Value[object](None))
        self.DeclarePeriodicPublishEvent(period_s, 0.0, self._publish)
        # What was drawn is a side effect (like Drake's MeshcatVisualizer), remembered by the system.
        self._drawn_capture = -1
        self._drawn_plan = ""
        self._shown = None  # path of the capture drawing currently visible
        self._plan_shown = None  # path of the plan drawing currently visible
        self._drawn_target = None  # key of the current target drawn

    def _publish(self, context):
        from lapclip.systems.viz import meshcat_draw as draw

        seg = self._seg.Eval(context)
        loc = self._loc.Eval(context)
        if seg.capture_id != self._drawn_capture and loc.capture_id == seg.capture_id and len(seg.points):
            t = context.get_time()
            path = f"{self._prefix}/capture_{seg.capture_id}"
            points_W = seg.X_WC.multiply(np.asarray(seg.points, float).T).T
            draw.draw_cloud(self._meshcat, f"{path}/cloud", points_W, seg.labels)
            draw.draw_splines(self._meshcat, f"{path}/splines", loc.splines_W)
            draw.draw_targets(self._meshcat, f"{path}/targets", loc.targets)
            self._switch(self._shown, path, t)
            self._shown = path
            self._drawn_capture = seg.capture_id
        plan = self._plan.Eval(context) if self._plan.HasValue(context) else None
        plan_id = getattr(plan, "plan_id", "")
        if plan_id != self._drawn_plan:
            path = f"plans/{plan_id.replace('/', '_')}" if plan is not None else None  # "<id>/waypoint": one node
            if plan is not None:
                draw.draw_plan(self._meshcat, path, plan)
            self._switch(self._plan_shown, path, context.get_time())
            self._plan_shown, self._drawn_plan = path, plan_id
        target = self._target.Eval(context) if self._target.HasValue(context) else None
        key = (None if target is None or not target.found else
               (target.vessel, target.index, tuple(np.round(np.nan_to_num(target.p_W), 6))))
        if key != self._drawn_target:
            draw.draw_current_target(self._meshcat, "current_target", target)
            self._drawn_target = key

    def _switch(self, old: str | None, new: str | None, t: float) -> None:
        """Hide ``old``, show ``new`` (either may be None), live and in the recording at time ``t``."""
        for p, visible in ((old, False), (new, True)):
            if p is not None:
                self._meshcat.SetProperty(p, "visible", visible)        # the live page
                self._meshcat.SetProperty(p, "visible", visible, t)     # the recording, at its time
