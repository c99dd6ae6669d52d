"""The Panda's LCM side in the diagram: status decoding and the guarded position command.

- ``PandaStatusDecoder``: PANDA_STATUS (lcmt_panda_status) -> the station's ``panda.*`` outputs; a
  status older than ``timeout_s`` (wall clock, since its arrival) is stale (``fresh`` false).
- ``CommandGuard``: the controller's joint position command -> lcmt_panda_command (position mode),
  stamped with WALL-CLOCK utime (drake-franka-driver drops commands more than --expire_sec from its
  clock; simulation time would be rejected). Before a command leaves, it checks the Panda's limits
  (docs/reference/panda-limits.md, with margin): positions inside the joint range, the step from the last
  sent command within v_max * dt and the change of that step within a_max * dt^2. A violating command is
  clamped to the limits and reported. A command that stays the same (the controller holds: STOP, a
  withdrawn plan) is approached so that the sent command stops there at a_max, without overshoot, even
  when it lies behind the moving command (STOP latches the measured position, which lags it). Without a
  fresh status nothing new is sent: the last command is repeated (position mode holds it) and the status
  says why. The first command equals the measured position.

- ``CommandPublisher``: publishes the guard's command on the command channel, tagged with the shared key
  when there is one (``command_auth.sign``: an HMAC over the encoded command, its utime included).

``MakeHardwareStation`` (diagrams/hardware.py) wires them to LCM with the scenario's ``LcmContract``
(systems/hardware/contract.py: channels, status timeout, command period, control mode).
"""

from __future__ import annotations

import time

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.systems.framework import LeafSystem

from lapclip.models.robot import PandaLimits
from lapclip.systems.hardware.contract import CONTROL_MODE_POSITION

LIMIT_MARGIN = 0.95        # command limits as a fraction of the published table


def wall_utime() -> int:
    return int(time.time() * 1e6)


class PandaStatusDecoder(LeafSystem):
    """lcmt_panda_status -> the station's state ports, with a staleness check on wall-clock age.

    .. pydrake_system::

        name: PandaStatusDecoder
        input_ports:
        - lcmt_panda_status
        output_ports:
        - panda.position_measured
        - panda.velocity_estimated
        - panda.state_estimated
        - panda.torque_external
        - fresh
    """

    def __init__(self, timeout_s: float, period_s: float = 0.001, clock=time.monotonic):
        super().__init__()
        from drake import lcmt_panda_status

        self._timeout = float(timeout_s)
        self._clock = clock
        self._status_port = self.DeclareAbstractInputPort("lcmt_panda_status",
                                                          Value[object](lcmt_panda_status()))
        # State: the last valid status and the wall-clock (monotonic) time it arrived.
        self._index = self.DeclareAbstractState(Value[object]((None, None)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        self.DeclareVectorOutputPort("panda.position_measured", 7, lambda c, o: o.SetFromVector(self._get(c, "q")))
        self.DeclareVectorOutputPort("panda.velocity_estimated", 7, lambda c, o: o.SetFromVector(self._get(c, "v")))
        self.DeclareVectorOutputPort("panda.state_estimated", 14, lambda c, o: o.SetFromVector(
            np.concatenate([self._get(c, "q"), self._get(c, "v")])))
        self.DeclareVectorOutputPort("panda.torque_external", 7, lambda c, o: o.SetFromVector(self._get(c, "tau")))
        self.DeclareAbstractOutputPort("fresh", lambda: AbstractValue.Make(""), self._calc_fresh)

    def _update(self, context, state):
        msg = self._status_port.Eval(context)
        last, _ = context.get_abstract_state(self._index).get_value()
        if msg.num_joints == 7 and (last is None or msg.utime != last.utime):
            state.get_mutable_abstract_state(self._index).set_value((msg, self._clock()))

    def _get(self, context, what: str) -> np.ndarray:
        msg, _ = context.get_abstract_state(self._index).get_value()
        if msg is None:
            return np.full(7, np.nan)
        field = {"q": msg.joint_position, "v": msg.joint_velocity, "tau": msg.joint_torque_external}[what]
        return np.asarray(field, float)

    def _calc_fresh(self, context, output):
        """Empty when the status is fresh, else the reason (e.g. "no status yet")."""
        msg, arrival = context.get_abstract_state(self._index).get_value()
        if msg is None:
            output.set_value("no PANDA_STATUS received yet")
        elif self._clock() - arrival > self._timeout:
            output.set_value(f"PANDA_STATUS stale for {self._clock() - arrival:.2f} s")
        elif msg.robot_mode == msg.kReflex:
            output.set_value("robot in reflex mode")
        else:
            output.set_value("")


class CommandGuard(LeafSystem):
    """The last check before a command leaves: limits, freshness, wall-clock stamp (module docstring).

    .. pydrake_system::

        name: CommandGuard
        input_ports:
        - panda.position
        - panda.position_measured
        - fresh
        output_ports:
        - lcmt_panda_command
        - status
    """

    def __init__(self, dt: float = 0.001, limits: PandaLimits | None = None,
                 control_mode: int = CONTROL_MODE_POSITION):
        super().__init__()
        from drake import lcmt_panda_command

        self._cmd_type = lcmt_panda_command
        self._control_mode = int(control_mode)
        lim = limits or PandaLimits()
        # Shrink each joint range about its middle (joints 4 and 6 are not symmetric about 0).
        mid = 0.5 * (lim.q_min + lim.q_max)
        half = 0.5 * (lim.q_max - lim.q_min) * LIMIT_MARGIN
        self._q_lo, self._q_hi = mid - half, mid + half
        self._dq_max = lim.v_max * LIMIT_MARGIN * dt
        self._ddq_max = lim.a_max * LIMIT_MARGIN * dt * dt
        self._cmd_port = self.DeclareVectorInputPort("panda.position", 7)
        self._meas_port = self.DeclareVectorInputPort("panda.position_measured", 7)
        self._fresh_port = self.DeclareAbstractInputPort("fresh", AbstractValue.Make(""))
        self._index = self.DeclareAbstractState(Value[object]({"last": None, "step": np.zeros(7), "why": "idle"}))
        self.DeclarePeriodicUnrestrictedUpdateEvent(dt, 0.0, self._update)
        self.DeclareAbstractOutputPort("lcmt_panda_command", lambda: Value[object](lcmt_panda_command()),
                                       self._calc_command)
        self.DeclareAbstractOutputPort("status", lambda: AbstractValue.Make(""), self._calc_status)

    def guard(self, last, step, q_cmd, q_meas, fresh: str, still: bool = False):
        """Pure logic: (q to send or None, step, reason). Exposed for tests. ``still``: the command is the
        same as the period before (a hold): brake to stop on it rather than overshoot it."""
        if fresh:
            return last, np.zeros(7), f"holding: {fresh}"
        if last is None:  # the first command equals the measured position
            if not np.all(np.isfinite(q_meas)):
                return None, np.zeros(7), "holding: no valid measured position"
            return np.asarray(q_meas, float).copy(), np.zeros(7), "latched the measured position"
        q_cmd = np.asarray(q_cmd, float)
        if not np.all(np.isfinite(q_cmd)):
            return last, np.zeros(7), "holding: the controller sent a non-finite command"
        why = []
        target = np.clip(q_cmd, self._q_lo, self._q_hi)
        if np.any(target != q_cmd):
            why.append("position limit")
        d = target - last
        if still:  # the largest step from which the command still stops on the target at a_max
            dist = np.abs(d)
            d = np.sign(d) * np.minimum(dist, self._ddq_max * (np.sqrt(2.0 * dist / self._ddq_max + 0.25) - 0.5))
        d_lim = np.clip(d, np.maximum(-self._dq_max, step - self._ddq_max),
                        np.minimum(self._dq_max, step + self._ddq_max))
        if np.any(np.abs(d_lim - d) > 1e-12):
            why.append("velocity/acceleration limit")
        q = last + d_lim
        return q, d_lim, ("clamped: " + ", ".join(why)) if why else "ok"

    def _update(self, context, state):
        mem = context.get_abstract_state(self._index).get_value()
        q_cmd = np.array(self._cmd_port.Eval(context), float)
        still = mem.get("cmd") is not None and np.array_equal(q_cmd, mem["cmd"])
        q, step, why = self.guard(mem["last"], mem["step"], q_cmd, self._meas_port.Eval(context),
                                  self._fresh_port.Eval(context), still)
        state.get_mutable_abstract_state(self._index).set_value({"last": q, "step": step, "why": why, "cmd": q_cmd})

    def _calc_command(self, context, output):
        q = context.get_abstract_state(self._index).get_value()["last"]
        msg = self._cmd_type()
        msg.utime = wall_utime()
        msg.control_mode_expected = self._control_mode
        if q is not None:
            msg.num_joint_position = 7
            msg.joint_position = [float(v) for v in q]
        output.set_value(msg)

    def _calc_status(self, context, output):
        output.set_value(context.get_abstract_state(self._index).get_value()["why"])


class CommandPublisher(LeafSystem):
    """Publishes the guard's lcmt_panda_command every ``period_s`` on ``channel`` of ``lcm``: the encoded
    message, followed by its tag when ``key`` is given (command_auth.py). Drake's LcmPublisherSystem
    cannot append the tag; this is the same periodic publish with it.

    .. pydrake_system::

        name: CommandPublisher
        input_ports:
        - lcmt_panda_command
    """

    def __init__(self, lcm, channel: str, period_s: float, key: bytes | None = None):
        super().__init__()
        from drake import lcmt_panda_command

        self._lcm, self._channel, self._key = lcm, channel, key
        self._port = self.DeclareAbstractInputPort("lcmt_panda_command", Value[object](lcmt_panda_command()))
        self.DeclarePeriodicPublishEvent(period_s, 0.0, self._publish)
        self.DeclareForcedPublishEvent(self._publish)

    def wire_bytes(self, msg) -> bytes:
        from lapclip.systems.hardware.command_auth import sign

        body = msg.encode()
        return body if self._key is None else sign(self._key, self._channel, body)

    def _publish(self, context):
        self._lcm.Publish(self._channel, self.wire_bytes(self._port.Eval(context)))
