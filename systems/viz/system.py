"""``MeshcatPerception``: draws what perception found, from inside the diagram (a publish event).

On every new capture: the cloud coloured by predicted class, the fitted splines and the clip targets,
under ``prefix/capture_<id>`` (default prefix "perception"), the earlier capture hidden; on every new
plan: its tip path under "plans/<plan id>". The visibility switches are recorded with their times, so a
Meshcat recording (replay.html) shows each capture's drawing while it was current.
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
    """

    def __init__(self, meshcat, *, period_s: float = 0.05, prefix: str = "perception"):
        super().__init__()
        self._meshcat = meshcat
        self._prefix = prefix
        self._seg = self.DeclareAbstractInputPort("segmentation", AbstractValue.Make(Segmentation()))
        self._loc = self.DeclareAbstractInputPort("localization", AbstractValue.Make(Localization()))
        self._plan = self.DeclareAbstractInputPort("plan", Value[object](None))
        self.DeclarePeriodicPublishEvent(period_s, 0.0, self._publish)
        # What was drawn is a side effect (like Drake's MeshcatVisualizer), remembered by the system.
        self._drawn_capture = -1
        self._drawn_plan = ""
        self._shown = None  # path of the capture drawing currently visible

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
            for p, visible in ((self._shown, False), (path, True)):
                if p is not None:
                    self._meshcat.SetProperty(p, "visible", visible)        # the live page
                    self._meshcat.SetProperty(p, "visible", visible, t)     # the recording, at its time
            self._shown = path
            self._drawn_capture = seg.capture_id
        plan = self._plan.Eval(context) if self._plan.HasValue(context) else None
        if plan is not None and plan.plan_id != self._drawn_plan:
            draw.draw_plan(self._meshcat, f"plans/{plan.plan_id}", plan)
            self._drawn_plan = plan.plan_id
