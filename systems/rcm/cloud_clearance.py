"""Plan clearance from the capture a plan was made from: the planner's scene query, per plan request.

:class:`CloudClearance` is what the gate's planning worker holds (systems/operator/planning.py). For each
plan request it makes a :class:`CaptureClearance` from the request's ``cloud`` (the capture the target was
localized in): the occupancy of systems/rcm/occupancy.py with the tool's own points dropped at the joint
positions of that capture (the first request of a capture starts where the capture was taken: the gate
plans only with the arm at rest after the capture), and the target vessel dropped between the jaws at the
clip pose (a clip request's target, a retraction's start). A new capture (a re-acquisition, the next clip)
makes a new occupancy. The same code runs on the simulated bench and on the arm; in simulation a
``check`` (the phantom-mesh ShaftClearance, q -> m) is evaluated at the same samples and recorded beside
the deciding figure, never deciding.

``verify_plan`` (plan_checks.py) calls ``plan_clearance(Q, R_WT, p_WT)`` of the query it is given.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
from pydrake.math import RigidTransform

from lapclip.systems.rcm.config import CloudClearanceConfig
from lapclip.systems.rcm.occupancy import JAW_BASE_M, SHAFT_LENGTH_M, Occupancy, occupancy_points


class CaptureClearance:
    """The scene query of one plan request: the occupancy of its capture (see the module docstring).

    Args:
        occupancy: the Occupancy, or None when the request carries no usable capture.
        why: why there is no occupancy (the plan is then refused with it).
        check: optional q (7,) -> clearance m (the simulator's truth), recorded beside.
    """

    def __init__(self, occupancy: Occupancy | None, why: str = "", check=None):
        self.occupancy = occupancy
        self.why = why
        self.check = check

    def plan_clearance(self, Q: np.ndarray, R_WT: np.ndarray, p_WT: np.ndarray) -> dict:
        """The smallest clearance over the plan samples Q (K, 7), R_WT (K, 3, 3), p_WT (K, 3) (W, m).

        Returns a dict: ``clearance_m`` (the deciding figure; -inf with ``refusal`` when there is no
        capture), ``k`` (the sample), ``p_W`` and ``obstacle_W`` ((3,) lists, m), ``behind_tip_m``,
        ``source`` ("cloud") and, with a check, ``check_clearance_m``.
        """
        out = {"source": "cloud"}
        if self.check is not None:
            out["check_clearance_m"] = float(min((self.check(q) for q in Q), default=np.inf))
        if self.occupancy is None:
            out.update(clearance_m=-np.inf, k=0, refusal=self.why or "no capture to verify the clearance against")
            return out
        found = self.occupancy.shaft_clearance(R_WT, p_WT)
        out.update(clearance_m=found.clearance_m, k=max(found.k, 0), behind_tip_m=found.behind_tip_m,
                   p_W=None if found.p_W is None else [float(v) for v in found.p_W],
                   obstacle_W=None if found.obstacle_W is None else [float(v) for v in found.obstacle_W])
        return out

    def __call__(self, q) -> float:
        raise TypeError("a CaptureClearance answers plan_clearance(Q, R_WT, p_WT), not single configurations")


class CloudClearance:
    """Makes the scene query of each plan request from its capture (see the module docstring).

    Args:
        X_WR: the trocar frame in W.
        config: CloudClearanceConfig.
        check: optional q -> clearance m recorded beside the deciding figure (simulation: ShaftClearance).
        plant: a Panda + tool MultibodyPlant for the tool's pose (default: one of its own).
        keep: how many captures' occupancies are kept.
    """

    def __init__(self, X_WR: RigidTransform, config: CloudClearanceConfig | None = None, *, check=None, plant=None,
                 keep: int = 2):
        self.p_WR = np.asarray(X_WR.translation(), float)
        self.config = config or CloudClearanceConfig()
        self.check = check
        self._plant = plant
        self._context = None
        self._keep = keep
        self._capture_q: OrderedDict[int, np.ndarray] = OrderedDict()
        self._occupancies: OrderedDict[tuple, Occupancy] = OrderedDict()

    def tip_pose(self, q: np.ndarray) -> RigidTransform:
        """X_WT at joint positions q (7,), rad."""
        if self._plant is None:
            from lapclip.models.robot import MakePandaPlant

            self._plant, _, _ = MakePandaPlant()
        if self._context is None:
            self._context = self._plant.CreateDefaultContext()
        self._plant.SetPositions(self._context, np.asarray(q, float))
        return self._plant.CalcRelativeTransform(self._context, self._plant.world_frame(),
                                                 self._plant.GetFrameByName("clip_tip"))

    def tool_axis(self, X_WT: RigidTransform) -> tuple[np.ndarray, np.ndarray]:
        """(jaws' end, back end) (3,) each in W of the tool at the tip pose X_WT, m."""
        M = X_WT.GetAsMatrix4()
        z = M[:3, 2]
        return M[:3, 3] + JAW_BASE_M * z, M[:3, 3] - (JAW_BASE_M + SHAFT_LENGTH_M) * z

    def plan_clearance(self, Q, R_WT, p_WT) -> dict:
        raise TypeError("CloudClearance verifies against a capture: pass for_request(request), not the maker")

    def for_request(self, request) -> CaptureClearance:
        """The CaptureClearance of a gate PlanRequest (``cloud``, ``kind``, ``q``, ``X_WT``)."""
        cloud = getattr(request, "cloud", None)
        if cloud is None or not getattr(cloud, "ok", False):
            why = "no capture to verify the shaft clearance against"
            if cloud is not None and cloud.reason:
                why += f" ({cloud.reason})"
            return CaptureClearance(None, why, self.check)
        cid = int(cloud.capture_id)
        if cid not in self._capture_q:
            self._capture_q[cid] = np.asarray(request.q, float).copy()
            while len(self._capture_q) > self._keep:
                self._capture_q.popitem(last=False)
        X_clip = request.X_WT if request.kind == "clip" and request.X_WT is not None else self.tip_pose(request.q)
        key = (cid, tuple(np.round(X_clip.GetAsMatrix4()[:3].ravel(), 5)))
        occ = self._occupancies.get(key)
        if occ is None:
            occ = self.occupancy(cloud, self._capture_q[cid], X_clip)
            self._occupancies[key] = occ
            while len(self._occupancies) > 2 * self._keep:
                self._occupancies.popitem(last=False)
        return CaptureClearance(occ, "", self.check)

    def occupancy(self, cloud, q_capture: np.ndarray, X_WT_clip: RigidTransform | None) -> Occupancy:
        """The Occupancy of a Cloud taken at q_capture (7,) with the jaws at X_WT_clip (None: none)."""
        axis = self.tool_axis(self.tip_pose(q_capture))
        points = occupancy_points(cloud.points, cloud.X_WC, X_WT_clip, axis, self.config)
        return Occupancy(points, self.p_WR, self.config)


def scene_query_for(config, X_WR: RigidTransform, *, truth=None, hardware: bool = False):
    """The planner's scene query that PlannerConfig.clearance names: a CloudClearance ("cloud"; ``truth``
    recorded beside it), ``truth`` itself ("truth", simulation only) or None ("none")."""
    if config.clearance == "none":
        return None
    if config.clearance == "truth":
        if hardware or truth is None:
            raise ValueError("planner.clearance 'truth' needs the simulated station (the phantom's meshes); "
                             "use 'cloud'")
        return truth
    return CloudClearance(X_WR, config.cloud, check=None if hardware else truth)


def plan_clearances_mm(events, plan_ids) -> dict:
    """The report's clearance figures of one clip, mm: the smallest shaft clearance its approved plans
    (``plan_ids``) were verified with (``clearance_mm``) and the simulator's phantom-mesh figure at the same
    samples (``truth_clearance_mm``; None on hardware), from the gate's "plan" / "plan_retract" events."""
    ids = set(plan_ids)
    out = {}
    for key, field_name in (("clearance_mm", "clearance_m"), ("truth_clearance_mm", "check_clearance_m")):
        values = [getattr(e, field_name) for e in events if e.type in ("plan", "plan_retract") and e.plan_id in ids
                  and getattr(e, field_name, None) is not None]
        out[key] = float(min(values)) * 1e3 if values else None
    return out


def clearance_summary(clips: list[dict]) -> dict:
    """summary.json's clearance figures over report clips: both lists (mm) and the largest difference of the
    two figures of a clip (``clearance_disagreement_mm``: |cloud - truth|, None without both)."""
    both = [(c.get("clearance_mm"), c.get("truth_clearance_mm")) for c in clips]
    diffs = [abs(a - b) for a, b in both if a is not None and b is not None]
    return {"clearance_mm": [a for a, _ in both], "truth_clearance_mm": [b for _, b in both],
            "clearance_disagreement_mm": round(max(diffs), 3) if diffs else None}


def clearance_text(verification: dict) -> str:
    """The plan preview's clearance line from a Plan's ``verification``: the smallest shaft clearance, where
    along the plan (time, phase, distance behind the tip) and against what; "" when none was checked."""
    d = verification.get("min_clearance_m")
    if d is None or not np.isfinite(d):
        return ""
    text = f"min shaft clearance {d * 1e3:.1f} mm"
    if "min_clearance_t_s" in verification:
        text += f" at t = {verification['min_clearance_t_s']:.2f} s ({verification.get('min_clearance_phase', '')})"
    if "min_clearance_behind_tip_m" in verification:
        text += f", {verification['min_clearance_behind_tip_m'] * 1e3:.0f} mm behind the tip"
    if verification.get("clearance_source"):
        text += f", from the {verification['clearance_source']}"
    if "check_clearance_m" in verification and np.isfinite(verification["check_clearance_m"]):
        text += f" (phantom meshes: {verification['check_clearance_m'] * 1e3:.1f} mm)"
    return text
