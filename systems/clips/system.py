"""Sim-only LeafSystems of the placed clips.

``ClipEvaluator`` watches the gate: at each "close" event it takes the tip pose X_WT from the arm's
measured state (its own plant, forward kinematics), scores it against the true centreline
(evaluate.py), and appends a placed clip to its state; it also keeps the largest RCM deviation the
controller reported per plan. Output ``placed_clips``: list of dicts {vessel, index, t, X_WT,
plan_id, success, lateral_error_m, angle_error_deg, reason, target_error_m, tip_error_m,
tracking_error_m}; output ``rcm_max``: plan id -> largest RCM error, m.

``ClipPoses`` (inside the simulated station) turns placed clips into the poses of the station's clip
bodies (FramePoseVector for SceneGraph): a placed clip's body sits at its X_WT, the others are parked
far below the table, where no camera sees them. So clips placed during a run appear in later clouds,
as in the paper, with no Python outside the diagram.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.geometry import FramePoseVector
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

from lapclip.systems.clips.evaluate import diagnose, evaluate_clip

# Where unplaced clip bodies wait (W), m: far below the table and out of every crop box.
PARKED = RigidTransform([0.0, 0.0, -5.0])


@dataclass
class _EvalState:
    placed: list = field(default_factory=list)
    seen_events: int = 0
    rcm_max: dict = field(default_factory=dict)

    def __deepcopy__(self, memo):
        other = copy.copy(self)
        other.placed, other.rcm_max = list(self.placed), dict(self.rcm_max)
        return other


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

    Args:
        plant: a finalized MultibodyPlant of the Panda with the tool (MakePandaPlant), for the tip pose.
        centrelines_W: vessel name -> (M, 3) true centreline in W.
        period_s: how often it looks at the gate's events.
        on_clip: optional callback(placed_clip_dict) for console progress.
    """

    def __init__(self, plant, centrelines_W: dict, *, period_s: float = 0.01, on_clip=None,
                 tip_frame: str = "clip_tip"):
        super().__init__()
        self._plant = plant
        self._plant_context = plant.CreateDefaultContext()
        self._tip = plant.GetFrameByName(tip_frame)
        self._centrelines = {k: np.asarray(v, float) for k, v in centrelines_W.items()}
        self._on_clip = on_clip
        self._events = self.DeclareAbstractInputPort("events", Value[object]([]))
        self._records = self.DeclareAbstractInputPort("records", Value[object]([]))
        self._ctrl = self.DeclareAbstractInputPort("controller_status", AbstractValue.Make({}))
        self._state_port = self.DeclareVectorInputPort("panda.state_estimated", 14)
        self._state = self.DeclareAbstractState(Value[object](_EvalState()))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period_s, 0.0, self._update)
        self.DeclareAbstractOutputPort("placed_clips", lambda: Value[object]([]),
                                       lambda c, o: o.set_value(list(self._s(c).placed)))
        self.DeclareAbstractOutputPort("rcm_max", lambda: Value[object]({}),
                                       lambda c, o: o.set_value(dict(self._s(c).rcm_max)))

    def _s(self, context) -> _EvalState:
        return context.get_abstract_state(self._state).get_value()

    def tip_pose(self, q: np.ndarray) -> RigidTransform:
        self._plant.SetPositions(self._plant_context, np.asarray(q, float)[: self._plant.num_positions()])
        return self._plant.CalcRelativeTransform(self._plant_context, self._plant.world_frame(), self._tip)

    def _update(self, context, state):
        s = copy.deepcopy(self._s(context))
        ctrl = self._ctrl.Eval(context) if self._ctrl.HasValue(context) else {}
        if ctrl.get("plan_id"):
            measured = [float(ctrl[k]) for k in ("max_rcm_error_m", "rcm_error_measured_m")
                        if ctrl.get(k) is not None and np.isfinite(ctrl[k])]
            if measured:
                s.rcm_max[ctrl["plan_id"]] = max([s.rcm_max.get(ctrl["plan_id"], 0.0)] + measured)
        events = self._events.Eval(context) if self._events.HasValue(context) else []
        if len(events) > s.seen_events:
            records = self._records.Eval(context) if self._records.HasValue(context) else []
            q = np.asarray(self._state_port.Eval(context))[:7]
            for event in events[s.seen_events:]:
                if event["type"] == "close":
                    s.placed.append(self._place(event, q, records))
            s.seen_events = len(events)
        state.get_mutable_abstract_state(self._state).set_value(s)

    def _place(self, event, q, records) -> dict:
        X_WT = self.tip_pose(q)
        vessel, index = event["vessel"], int(event["index"])
        result = evaluate_clip(X_WT, self._centrelines[vessel])
        record = next((r for r in records if (r.vessel, r.index) == (vessel, index)), None)
        if record is not None:
            result.update(diagnose(record.target, X_WT, self._centrelines[vessel]))
            if record.X_WT_planned is not None:
                result["tracking_error_m"] = float(np.linalg.norm(X_WT.translation()
                                                                  - record.X_WT_planned.translation()))
        placed = dict(result, vessel=vessel, index=index, t=float(event["t"]), X_WT=X_WT,
                      plan_id=event.get("plan_id", ""))
        if self._on_clip is not None:
            self._on_clip(placed)
        return placed


class ClipPoses(LeafSystem):
    """Placed clips -> FramePoseVector of the station's clip body frames (parked when not placed).

    Input ``placed_clips`` (list of dicts with "X_WT", in placement order) may stay unconnected: all
    bodies are then parked. ``frame_ids``: the SceneGraph frames of the clip bodies, one per clip slot.
    """

    def __init__(self, frame_ids: list):
        super().__init__()
        self._frame_ids = list(frame_ids)
        self._placed = self.DeclareAbstractInputPort("placed_clips", Value[object]([]))
        self.DeclareAbstractOutputPort("poses", lambda: AbstractValue.Make(FramePoseVector()), self._calc)

    def _calc(self, context, output):
        placed = self._placed.Eval(context) if self._placed.HasValue(context) else []
        poses = output.get_mutable_value()
        poses.clear()
        for k, frame_id in enumerate(self._frame_ids):
            poses.set_value(frame_id, placed[k]["X_WT"] if k < len(placed) else PARKED)
