"""ToolRegistration: the thin LeafSystem around registration.py (the shaft in each capture)."""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.math import RigidTransform
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem

from lapclip.systems.calibration.config import CalibrationConfig
from lapclip.systems.calibration.registration import (
    CameraCorrection,
    ShaftFit,
    ToolObservation,
    estimate_camera_correction,
    observe_tool,
    offset_at,
    rebase,
    shaft_centre_W,
)

# Views kept for the joint estimate of X_WC (the newest ones).
MAX_VIEWS = 16


def observation_status(obs: ToolObservation) -> str:
    """One line: what the last capture showed of the shaft (e.g. "capture 3: shaft 812 points, rms 0.08 mm")."""
    if obs.request <= 0:
        return "waiting for a capture request"
    f = obs.fit
    if not f.ok:
        return f"capture {obs.request}: {f.reason}"
    return (f"capture {obs.request}: shaft {f.n_points} points, rms {f.rms_m * 1e3:.2f} mm, "
            f"{obs.elapsed_s * 1e3:.0f} ms")


class ToolRegistration(LeafSystem):
    """Registers the clip applier's shaft in each capture against where the believed camera pose puts it.

    .. pydrake_system::

        name: ToolRegistration
        input_ports:
        - point_cloud
        - panda.position_measured
        - X_WC
        - capture_request
        output_ports:
        - observation
        - correction
        - X_WC
        - capture_request
        - status

    * ``point_cloud``: the raw camera cloud (Drake PointCloud in C, m; the station's ``camera.point_cloud``).
    * ``panda.position_measured``: (7,) measured joints, rad: the shaft's pose by forward kinematics.
    * ``X_WC``: the believed camera pose (the station's ``camera.X_WC``).
    * ``capture_request``: the gate's counter; a registration runs when it increases (the same capture as
      the point-cloud source's).
    * ``observation``: the latest registration.ToolObservation (``request`` = the counter it answered),
      predicted with the corrected pose in effect before that capture (the one its targets were seen with).
    * ``correction``: registration.CameraCorrection of X_WC from the views so far (refused until they
      observe all six directions).
    * ``X_WC``: the corrected camera pose (``config.correct_camera``; else the input): after each capture,
      the joint estimate when it observes all six directions, else the current pose moved by the shaft's
      offset at its seen stretch (across the shaft); a move above max_target_correction_m is not taken.
    * ``capture_request``: the input counter, forwarded once this capture is registered (the point-cloud
      source then captures, one poll later, with the corrected pose).
    * ``status``: one line.

    Nothing comes from a simulator's truth: the same system runs on the real arm.

    Args:
        plant: a finalized MultibodyPlant of the Panda and the clip applier (its own; frame ``clip_shaft``).
        config: CalibrationConfig. p_WR: (3,) the trocar point in W (its stretch of shaft is left out).
        poll_period_s: how often the capture request is checked, s.
    """

    def __init__(self, plant, config: CalibrationConfig | None = None, *, p_WR=None, poll_period_s: float = 0.01):
        super().__init__()
        self._config = config or CalibrationConfig()
        self._plant = plant
        self._plant_context = plant.CreateDefaultContext()
        self._frame_S = plant.GetFrameByName("clip_shaft")
        self._p_WR = None if p_WR is None else np.asarray(p_WR, float)
        self._cloud_port = self.DeclareAbstractInputPort("point_cloud", AbstractValue.Make(PointCloud()))
        self._q_port = self.DeclareVectorInputPort("panda.position_measured", 7)
        self._X_WC_port = self.DeclareAbstractInputPort("X_WC", AbstractValue.Make(RigidTransform()))
        self._request_port = self.DeclareAbstractInputPort("capture_request", AbstractValue.Make(0))
        self._obs = self.DeclareAbstractState(Value[object](ToolObservation()))
        self._views = self.DeclareAbstractState(Value[object](()))
        self._corr = self.DeclareAbstractState(Value[object](CameraCorrection()))
        self._last = self.DeclareAbstractState(AbstractValue.Make(0))
        self._X = self.DeclareAbstractState(Value[object](None))  # the corrected X_WC (None: none yet)
        self.DeclareStateOutputPort("observation", self._obs)
        self.DeclareStateOutputPort("correction", self._corr)
        self.DeclareAbstractOutputPort("X_WC", lambda: AbstractValue.Make(RigidTransform()), self._out_X_WC)
        self.DeclareAbstractOutputPort("capture_request", lambda: AbstractValue.Make(0),
                                       lambda c, o: o.set_value(int(self._state(c, self._last))))
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(""),
                                       lambda c, o: o.set_value(observation_status(self._state(c, self._obs))))
        self.DeclarePeriodicUnrestrictedUpdateEvent(poll_period_s, 0.0, self._poll)

    def _state(self, context, index):
        return context.get_abstract_state(int(index)).get_value()

    def _out_X_WC(self, context, output):
        X = self._state(context, self._X)
        output.set_value(X if X is not None and self._config.correct_camera else self._X_WC_port.Eval(context))

    def X_WS(self, q: np.ndarray) -> RigidTransform:
        """The shaft frame S in W for joint positions q (7,) rad."""
        self._plant.SetPositions(self._plant_context, np.asarray(q, float))
        return self._frame_S.CalcPoseInWorld(self._plant_context)

    def _poll(self, context, state):
        if not self._request_port.HasValue(context):
            return
        req = int(self._request_port.Eval(context))
        if req <= self._state(context, self._last):
            return
        state.get_mutable_abstract_state(int(self._last)).set_value(req)
        pc = self._cloud_port.Eval(context)
        xyz = pc.xyzs().T if pc.size() > 0 else np.zeros((0, 3))
        X_in = self._X_WC_port.Eval(context)
        X_cur = self._state(context, self._X) if self._config.correct_camera else None
        X_cur = X_in if X_cur is None else X_cur
        q = np.asarray(self._q_port.Eval(context), float)
        if not np.all(np.isfinite(q)):  # no measured arm state yet (a stale robot status): nothing to register
            obs = ToolObservation(request=req, time_s=context.get_time(), X_WC=X_cur,
                                  fit=ShaftFit(reason="no finite measured joint positions: the tool is not placed"))
        else:
            obs = observe_tool(xyz, self.X_WS(q), X_cur, self._config, p_WR=self._p_WR, request=req,
                               time_s=context.get_time())
        state.get_mutable_abstract_state(int(self._obs)).set_value(obs)
        if not obs.ok:
            return
        views = (self._state(context, self._views) + (rebase(obs, X_in),))[-MAX_VIEWS:]
        state.get_mutable_abstract_state(int(self._views)).set_value(views)
        corr = estimate_camera_correction(views, X_in, self._config)
        state.get_mutable_abstract_state(int(self._corr)).set_value(corr)
        if corr.ok:
            X_new = corr.X_WC
        else:
            d = offset_at(obs, shaft_centre_W(obs), self._config)
            X_new = RigidTransform(X_cur.rotation(), X_cur.translation() - d)
        p_C = X_cur.inverse().multiply(shaft_centre_W(obs))  # how far the correction moves the tool's place
        if np.linalg.norm(X_new.multiply(p_C) - X_in.multiply(p_C)) <= self._config.max_target_correction_m:
            state.get_mutable_abstract_state(int(self._X)).set_value(X_new)
