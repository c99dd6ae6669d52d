"""SplineLocalizer: the Drake system around :func:`localize.localize_vessel`."""

from __future__ import annotations

import logging

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import EventStatus, LeafSystem

from lapclip.systems.localizer.config import LocalizerConfig
from lapclip.systems.localizer.localize import localize_vessel, validate_config
from lapclip.systems.localizer.targets import make_targets
from lapclip.systems.types import VESSEL_TARGET_LABEL, VESSELS, Localization, Segmentation, VesselStatus

log = logging.getLogger(__name__)


def localize_segmentation(seg: Segmentation, config: LocalizerConfig) -> tuple[Localization, str]:
    """Both vessels of one segmentation -> (Localization, status line). Never raises for bad data."""
    fractions = list(config.fractions)
    p_WR = np.asarray(config.p_WR, float)
    loc = Localization(capture_id=seg.capture_id)
    if not seg.ok:
        for v in VESSELS:
            loc.splines_W[v] = loc.splines_C[v] = None
            loc.targets += make_targets(None, v, fractions, p_WR, 0.0)
            loc.status[v] = VesselStatus(v, False, 0, float("nan"), f"{v}: no segmentation ({seg.reason})")
        return loc, f"capture {seg.capture_id}: not localized: {seg.reason}"
    points = np.asarray(seg.points)
    labels = np.asarray(seg.labels).ravel()
    parts = []
    for v in VESSELS:
        if points.ndim != 2 or points.shape[-1] != 3 or len(labels) != len(points):
            region = np.zeros((0, 3))
            bad = f"points {points.shape} and labels {labels.shape} do not match"
        else:
            region, bad = points[labels == VESSEL_TARGET_LABEL[v]], ""
        r = localize_vessel(region, seg.X_WC, v, config)
        if bad:
            r.status.reason = f"{v}: {bad}"
        loc.splines_W[v], loc.splines_C[v] = r.spline_W, r.spline_C
        loc.targets += r.targets
        loc.status[v] = r.status
        if r.status.found:
            flags = sorted({f for t in r.targets for f in t.flags if "room" in f})
            parts.append(f"{v}: {r.status.n_points} points, {r.spline_W.length * 1e3:.0f} mm spline, "
                         f"{r.elapsed_s * 1e3:.0f} ms" + (f" ({len(flags)} flagged)" if flags else ""))
        else:
            parts.append(r.status.reason)
    return loc, f"capture {seg.capture_id}: " + "; ".join(parts)


class SplineLocalizer(LeafSystem):
    """Skeletonizes each target region, fits the vessel splines and offers six clip targets.

    .. pydrake_system::

        name: SplineLocalizer
        input_ports:
        - segmentation
        output_ports:
        - localization
        - status

    ``segmentation`` is a :class:`lapclip.systems.types.Segmentation` (points in C, labels 0/1/2,
    X_WC). A periodic unrestricted update (``config.update_period_s``) localizes when a new
    ``capture_id`` arrives and stores the result; ``localization`` (types.Localization: splines in W
    and C, the six targets duct first, a VesselStatus per vessel) and ``status`` (str) only read the
    state. The trocar point and the course direction come from the config. A forced unrestricted
    update does the same on demand (tests: ``ExecuteForcedEvents``).
    """

    def __init__(self, config: LocalizerConfig | None = None):
        super().__init__()
        self._config = config or LocalizerConfig()
        validate_config(self._config)
        self._segmentation_port = self.DeclareAbstractInputPort("segmentation", AbstractValue.Make(Segmentation()))
        empty, _ = localize_segmentation(Segmentation(), self._config)
        self._loc_index = self.DeclareAbstractState(AbstractValue.Make(empty))
        self._status_index = self.DeclareAbstractState(AbstractValue.Make("waiting for a segmentation"))
        self._id_index = self.DeclareAbstractState(AbstractValue.Make(-1))
        self.DeclareStateOutputPort("localization", self._loc_index)
        self.DeclareStateOutputPort("status", self._status_index)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._config.update_period_s, 0.0, self._update)
        self.DeclareForcedUnrestrictedUpdateEvent(self._update)

    @property
    def config(self) -> LocalizerConfig:
        return self._config

    def _update(self, context, state) -> EventStatus:
        if not self._segmentation_port.HasValue(context):
            state.get_mutable_abstract_state(self._status_index).set_value("segmentation input not connected")
            return EventStatus.Succeeded()
        seg = self._segmentation_port.Eval(context)
        last = context.get_abstract_state(self._id_index).get_value()
        if seg.capture_id == last or seg.capture_id < 0:
            return EventStatus.DidNothing()
        try:
            loc, status = localize_segmentation(seg, self._config)
        except Exception as e:  # a bug must not stop the diagram: report it in the status
            log.exception("localizer failed")
            loc, _ = localize_segmentation(Segmentation(capture_id=seg.capture_id, reason="internal error"),
                                           self._config)
            status = f"capture {seg.capture_id}: localizer error: {type(e).__name__}: {e}"
        state.get_mutable_abstract_state(self._loc_index).set_value(loc)
        state.get_mutable_abstract_state(self._status_index).set_value(status)
        state.get_mutable_abstract_state(self._id_index).set_value(int(seg.capture_id))
        return EventStatus.Succeeded()
