"""RCM motion through the trocar: ptsd task space, clip planning by search, the 1 kHz diff-IK QP controller.

Modules:
    ptsd: pure numpy ptsd (pan, tilt, spin, depth) <-> tip pose / twist maps about an RCM frame R.
    qp: ``RcmQp``, the joint-velocity QP (osqp, fixed sparsity, updated in place, warm-started).
    kinematics: ``RcmKinematics`` (Jacobians and RCM error from a cached plant context).
    planner: ``ClipPlanner`` / ``plan_clip`` / ``plan_retract`` -> ``lapclip.systems.types.Plan``.
    searchplan: the planner's candidates, the search over each, the unreachability certificate, the IK cache.
    search: ``LaneSearch``, the joint-path search along a ptsd path (lanes of the redundancy + DP).
    fastkin: ``BatchKinematics`` and the held-joint Newton, numpy over many configurations at once.
    tracking: the diff-IK tracking of ptsd phases (the planner's last resort).
    paths: the ptsd lines of a plan's phases and their time scaling (the planner's TOPP, or toppra).
    plan_checks: ``failed_plan`` and ``verify_plan`` (limits, RCM tolerance, clearance of a sampled plan).
    occupancy: the occupancy of one capture and the shaft's clearance from it (pure functions, a KD-tree).
    cloud_clearance: ``CloudClearance``, the planner's scene query per plan request, from its capture.
    controller: ``RcmController`` LeafSystem and its pure logic ``RcmTracker``.
    config: ``PlannerConfig`` (Scenario.planner) and ``ControllerConfig`` (Scenario.controller).
"""

from lapclip.systems.rcm.config import ControllerConfig, PlannerConfig

__all__ = ["ControllerConfig", "PlannerConfig"]
