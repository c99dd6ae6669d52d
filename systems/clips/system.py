"""Sim-only LeafSystems of the placed clips (docs/architecture.md, "The diagram" and "Metrics").

``ClipEvaluator`` watches the gate: at each "close" event (types.GateEvent) it takes the tip pose X_WT from
the arm's measured state (its own plant, forward kinematics), scores it against the true centreline
(evaluate.py), and appends a types.PlacedClip to its state; it also keeps the largest RCM deviation the
controller reported (types.ControllerStatus) per plan id. Output ``placed_clips``: the tuple of PlacedClip
in placement order; output ``rcm_max``: plan id -> largest RCM error, m.

``ClipPoses`` (inside the simulated station) turns placed clips into the poses of the station's clip
bodies (FramePoseVector for SceneGraph): a placed clip's body sits at its X_WT, the others are parked
far below the table, where no camera sees them. So clips placed during a run appear in later clouds,
as in the paper, with no Python outside the diagram.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.geometry import FramePoseVector
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem

from lapclip.systems.clips.evaluate import diagnose, evaluate_clip
from lapclip.systems.types import ClipRecord, ControllerStatus, GateEvent, PlacedClip, _Immutable

# Where unplaced clip bodies wait (W), m: far below the table and out of every crop box.
PARKED = RigidTransform([0.0, 0.0, -5.0])


@dataclass(frozen=True)
class _EvalState(_Immutable):
    placed: tuple[PlacedClip, ...] = ()
    seen_events: int = 0
    rcm_max: dict = field(default_factory=dict)   # plan id -> m; a new dict on each change


class ClipEvaluator(LeafSystem):
    """Scores and places each closed clip (see the module docstring).

    .. pydrake_system::

        name: ClipEvaluator
        input_ports:
        - events
        - records
        - controller_status
        - panda.state_estimated
        output_ports:
        - placed_clips
        - rcm_max

    ``events``: the gate's tuple of types.GateEvent; ``records``: its tuple of types.ClipRecord (the
    localized target and the planned clip pose of each clip); ``controller_status``: types.ControllerStatus;
    ``panda.state_estimated``: (14,) measured [q rad; v rad/s].

    Args:
        plant: a finalized MultibodyPlant of the Panda with the tool (MakePandaPlant), for the tip pose.
        centrelines_W: vessel name -> (M, 3) true centreline in W.
        period_s: how often it looks at the gate's events.
        on_clip: optional callback(PlacedClip) for console progress.
    """

    def __init__(self, plant, centrelines_W: dict, *, period_s: float = 0.01, on_clip=None,
                 tip_frame: str = "clip_tip"):
        super().__init__()
        self._plant = plant
        self._plant_context = plant.CreateDefaultContext()
        self._tip = plant.GetFrameByName(tip_frame)
        self._centrelines = {k: np.asarray(v, float) for k, v in centrelines_W.items()}
        self._on_clip = on_clip
        self._events = self.DeclareAbstractInputPort("events", Value[object](()))
        self._records = self.DeclareAbstractInputPort("records", Value[object](()))
        self._ctrl = self.DeclareAbstractInputPort("controller_status", AbstractValue.Make(ControllerStatus()))
        self._state_port = self.DeclareVectorInputPort("panda.state_estimated", 14)
        self._state = self.DeclareAbstractState(Value[object](_EvalState()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        mine = {self.abstract_state_ticket(self._state)}   # functions of the state alone (cached until it changes)
        self.DeclareAbstractOutputPort("placed_clips", lambda: Value[object](()),
                                       lambda c, o: o.set_value(self._s(c).placed), prerequisites_of_calc=mine)
        self.DeclareAbstractOutputPort("rcm_max", lambda: Value[object]({}),
                                       lambda c, o: o.set_value(dict(self._s(c).rcm_max)), prerequisites_of_calc=mine)

    def _s(self, context) -> _EvalState:
        return context.get_abstract_state(self._state).get_value()

    def tip_pose(self, q: np.ndarray) -> RigidTransform:
        self._plant.SetPositions(self._plant_context, np.asarray(q, float)[: self._plant.num_positions()])
        return self._plant.CalcRelativeTransform(self._plant_context, self._plant.world_frame(), self._tip)

    def _update(self, context, state):
        s = self._s(context)
        rcm_max, placed, seen = s.rcm_max, s.placed, s.seen_events
        ctrl: ControllerStatus | None = self._ctrl.Eval(context) if self._ctrl.HasValue(context) else None
        if ctrl is not None and ctrl.plan_id:
            measured = [float(v) for v in (ctrl.max_rcm_error_m, ctrl.rcm_error_measured_m) if math.isfinite(v)]
            if measured:
                before = rcm_max[ctrl.plan_id] if ctrl.plan_id in rcm_max else 0.0
                worst = max([before] + measured)
                if ctrl.plan_id not in rcm_max or worst != before:
                    rcm_max = {**rcm_max, ctrl.plan_id: worst}
        events: tuple[GateEvent, ...] = self._events.Eval(context) if self._events.HasValue(context) else ()
        if len(events) > seen:
            records = self._records.Eval(context) if self._records.HasValue(context) else ()
            q = np.asarray(self._state_port.Eval(context))[:7]
            new = tuple(self._place(event, q, records) for event in events[seen:] if event.type == "close")
            placed, seen = placed + new, len(events)
        if rcm_max is not s.rcm_max or placed is not s.placed or seen != s.seen_events:
            state.get_mutable_abstract_state(self._state).set_value(
                _EvalState(placed=placed, seen_events=seen, rcm_max=rcm_max))
            return EventStatus.Succeeded()
        return EventStatus.DidNothing()     # (Drake then leaves the state, and what depends on it, alone)

    def _place(self, event: GateEvent, q, records: tuple[ClipRecord, ...]) -> PlacedClip:
        X_WT = self.tip_pose(q)
        vessel, index = event.vessel, int(event.index)
        centreline = self._centrelines[vessel]
        score = evaluate_clip(X_WT, centreline)
        extra = {}
        record = next((r for r in records if (r.vessel, r.index) == (vessel, index)), None)
        if record is not None:
            extra.update(diagnose(record.target, X_WT, centreline))
            if record.X_WT_planned is not None:
                extra["tracking_error_m"] = float(np.linalg.norm(X_WT.translation()
                                                                 - record.X_WT_planned.translation()))
        placed = PlacedClip(vessel=vessel, index=index, t_s=float(event.t), X_WT=X_WT, plan_id=event.plan_id or "",
                            success=score["success"], lateral_error_m=score["lateral_error_m"],
                            angle_error_rad=score["angle_error_rad"], along_shaft_m=score["along_shaft_m"],
                            reason=score["reason"], **extra)
        if self._on_clip is not None:
            self._on_clip(placed)
        return placed


class ClipPoses(LeafSystem):
    """Placed clips -> FramePoseVector of the station's clip body frames (parked when not placed).

    .. pydrake_system::

        name: ClipPoses
        input_ports:
        - placed_clips
        output_ports:
        - poses

    Input ``placed_clips`` (a sequence of types.PlacedClip, or anything with an ``X_WT``, in placement
    order) may stay unconnected: all bodies are then parked. ``frame_ids``: the SceneGraph frames of the
    clip bodies, one per clip slot.
    """

    def __init__(self, frame_ids: list):
        super().__init__()
        self._frame_ids = list(frame_ids)
        self._placed = self.DeclareAbstractInputPort("placed_clips", Value[object](()))
        self.DeclareAbstractOutputPort("poses", lambda: AbstractValue.Make(FramePoseVector()), self._calc)

    def _calc(self, context, output):
        placed = self._placed.Eval(context) if self._placed.HasValue(context) else ()
        poses = output.get_mutable_value()
        poses.clear()
        for k, frame_id in enumerate(self._frame_ids):
            poses.set_value(frame_id, placed[k].X_WT if k < len(placed) else PARKED)
