"""ToolRegistration: the thin LeafSystem around registration.py (the shaft in each capture)."""

from __future__ import annotations

import dataclasses

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.math import RigidTransform
from pydrake.perception import PointCloud
from pydrake.systems.framework import EventStatus, LeafSystem

from lapclip.systems.calibration.config import CalibrationConfig
from lapclip.systems.calibration.estimate import CameraCorrection, estimate_camera_correction
from lapclip.systems.calibration.registration import ShaftFit, ToolObservation, observe_tool, rebase, shaft_centre_W
from lapclip.systems.types import _Immutable

# Views kept for the joint estimate of X_WC (the newest ones; a procedure makes two captures per clip).
MAX_VIEWS = 32


def observation_status(obs: ToolObservation, corr: CameraCorrection | None = None, X_WC=None) -> str:
    """One line: what the last capture showed of the shaft and, given the correction ``corr`` of the believed
    ``X_WC``, what it corrects (e.g. "capture 3: shaft 812 points, rms 0.08 mm, 9 ms; camera corrected
    11.20 mm, 0.500 deg from 3 views, 5 of 6 directions observed, residual 0.010 mm")."""
    if obs.request <= 0:
        return "waiting for a capture request"
    f = obs.fit
    text = (f"capture {obs.request}: {f.reason}" if not f.ok else
            f"capture {obs.request}: shaft {f.n_points} points, rms {f.rms_m * 1e3:.2f} mm, "
            f"{obs.elapsed_s * 1e3:.0f} ms")
    if corr is not None and X_WC is not None and corr.n_views > 0:
        move, angle = corr.size(X_WC)
        text += (f"; camera corrected {move * 1e3:.2f} mm, {np.degrees(angle):.3f} deg from {corr.n_views} views, "
                 f"{corr.n_observed} of 6 directions observed, residual {corr.residual_m * 1e3:.3f} mm")
    return text


class _Capture(_Immutable):
    """The registered capture, held by reference: the state is copied at every poll, the cloud only when the
    point-cloud source reads the output port."""

    def __init__(self, cloud: PointCloud):
        self.cloud = cloud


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
        - point_cloud
        - capture_request
        - status

    * ``point_cloud``: the raw camera cloud (Drake PointCloud in C, m; the station's ``camera.point_cloud``).
    * ``panda.position_measured``: (7,) measured joints, rad: the shaft's pose by forward kinematics.
    * ``X_WC``: the believed camera pose (the station's ``camera.X_WC``).
    * ``capture_request``: the gate's counter; a registration runs when it increases (the same capture as
      the point-cloud source's).
    * ``observation``: the latest registration.ToolObservation (``request`` = the counter it answered),
      predicted with the corrected pose in effect before that capture (the one its targets were seen with).
    * ``correction``: estimate.CameraCorrection of X_WC from the views of every capture so far (``ok`` once
      they observe all six directions; the directions observed, their uncertainty and the residual).
    * ``X_WC``: the corrected camera pose (``config.correct_camera``; else the input): after each capture,
      the joint estimate of all views (the directions they do not observe held at the believed pose); a
      move above max_target_correction_m at the tool is not taken.
    * ``point_cloud``: the capture registered last (``config.correct_camera``; else empty): the point-cloud
      source localizes in the very capture the shaft was registered in (one capture per request, on the arm
      too).
    * ``capture_request``: the input counter, forwarded once this capture is registered (the point-cloud
      source then takes the registered capture, one poll later, with the corrected pose).
    * ``status``: one line: the capture's shaft fit and the camera correction (size, views, directions
      observed, residual).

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
        self._pc = self.DeclareAbstractState(Value[object](_Capture(PointCloud())))  # the registered capture
        self.DeclareStateOutputPort("observation", self._obs)
        self.DeclareStateOutputPort("correction", self._corr)
        self.DeclareAbstractOutputPort("X_WC", lambda: AbstractValue.Make(RigidTransform()), self._out_X_WC)
        self.DeclareAbstractOutputPort("point_cloud", lambda: AbstractValue.Make(PointCloud()),
                                       lambda c, o: o.set_value(self._state(c, self._pc).cloud))
        self.DeclareAbstractOutputPort("capture_request", lambda: AbstractValue.Make(0),
                                       lambda c, o: o.set_value(int(self._state(c, self._last))))
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(""), self._out_status)
        self.DeclarePeriodicUnrestrictedUpdateEvent(poll_period_s, 0.0, self._poll)

    def _state(self, context, index):
        return context.get_abstract_state(int(index)).get_value()

    def _out_X_WC(self, context, output):
        X = self._state(context, self._X)
        output.set_value(X if X is not None and self._config.correct_camera else self._X_WC_port.Eval(context))

    def _out_status(self, context, output):
        output.set_value(observation_status(self._state(context, self._obs), self._state(context, self._corr),
                                            self._X_WC_port.Eval(context)))

    def X_WS(self, q: np.ndarray) -> RigidTransform:
        """The shaft frame S in W for joint positions q (7,) rad."""
        self._plant.SetPositions(self._plant_context, np.asarray(q, float))
        return self._frame_S.CalcPoseInWorld(self._plant_context)

    def _poll(self, context, state):
        # A poll without a new capture changes nothing and says so (Drake leaves the state untouched).
        if not self._request_port.HasValue(context):
            return EventStatus.DidNothing()
        req = int(self._request_port.Eval(context))
        if req <= self._state(context, self._last):
            return EventStatus.DidNothing()
        state.get_mutable_abstract_state(int(self._last)).set_value(req)
        pc = self._cloud_port.Eval(context)
        xyz = pc.xyzs().T if pc.size() > 0 else np.zeros((0, 3))
        if self._config.correct_camera:  # the point-cloud source localizes in this same capture
            state.get_mutable_abstract_state(int(self._pc)).set_value(_Capture(PointCloud(pc)))
        X_in = RigidTransform(self._X_WC_port.Eval(context))  # a copy: it is kept in the state
        X_cur = self._state(context, self._X) if self._config.correct_camera else None
        X_cur = X_in if X_cur is None else X_cur
        q = np.asarray(self._q_port.Eval(context), float)
        if not np.all(np.isfinite(q)):  # no measured arm state yet (a stale robot status): nothing to register
            obs = ToolObservation(request=req, time_s=context.get_time(), X_WC=X_cur,
                                  fit=ShaftFit(reason="no finite measured joint positions: the tool is not placed"))
        else:
            obs = observe_tool(xyz, self.X_WS(q), X_cur, self._config, p_WR=self._p_WR, request=req,
                               time_s=context.get_time())
        if not obs.ok:
            state.get_mutable_abstract_state(int(self._obs)).set_value(dataclasses.replace(obs, X_WC_used=X_cur))
            return
        # Every capture's view joins the views before (each predicted with the believed pose), and their joint
        # estimate is the pose from now on: the first view corrects across the shaft and its tilt, later
        # views with the shaft in other directions the rest.
        views = (self._state(context, self._views) + (rebase(obs, X_in),))[-MAX_VIEWS:]
        state.get_mutable_abstract_state(int(self._views)).set_value(views)
        corr = estimate_camera_correction(views, X_in, self._config)
        state.get_mutable_abstract_state(int(self._corr)).set_value(corr)
        p_C = X_cur.inverse().multiply(shaft_centre_W(obs))  # how far the correction moves the tool's place
        X_used = X_cur
        if np.linalg.norm(corr.X_WC.multiply(p_C) - X_in.multiply(p_C)) <= self._config.max_target_correction_m:
            X_used = corr.X_WC
            state.get_mutable_abstract_state(int(self._X)).set_value(X_used)
        state.get_mutable_abstract_state(int(self._obs)).set_value(
            dataclasses.replace(obs, camera=corr, X_WC_used=X_used if self._config.correct_camera else X_in))
