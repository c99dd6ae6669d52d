"""An obstacle only the camera sees: a rod across a clip's approach, rendered by the simulated camera but not in
the phantom's meshes. The cloud-based check alone refuses the plan through it (the phantom-mesh check would
pass it); the same capture replayed on the hardware diagram (memq://, the recorded cloud in a folder) gives
the same verdict; without the rod both checks pass the plan and agree within the stated margin."""

import dataclasses

import numpy as np
import pytest
from pydrake.lcm import DrakeLcm

from lapclip.diagrams.experiments.bench_rcm import clip_pose_through_trocar
from lapclip.diagrams.scenario import X_WP, X_WR, LoadScenario
from lapclip.diagrams.station import HoldStill, LoadScenarioPhantom, MakeStation
from lapclip.models.phantom.mesh import tube
from lapclip.models.robot import Q_HOME, MakePandaPlant
from lapclip.systems.clips.clearance import ShaftClearance
from lapclip.systems.operator.gate_core import PlanRequest
from lapclip.systems.operator.planning import run_request
from lapclip.systems.pointcloud.source import cloud_from_points
from lapclip.systems.rcm.cloud_clearance import CloudClearance
from lapclip.systems.rcm.planner import ClipPlanner

# |cloud - phantom mesh| of one plan where the scene is the phantom's (no placed clips): the noise margin
# (1.5 mm) against the 3 mm voxel grid's and the phantom mesh's spacing (docs/architecture.md).
AGREEMENT_M = 0.001


def _capture(scenario, phantom):
    """(raw points (N, 3) in C, X_WC) of the simulated camera, the arm holding at home."""
    station = MakeStation(scenario, phantom=phantom)
    _, context = HoldStill(station, scenario, 0.01)
    pc = station.GetOutputPort("camera.point_cloud").Eval(context)
    xyz = np.asarray(pc.xyzs()).T.copy()
    return xyz[np.all(np.isfinite(xyz), axis=1)], station.GetOutputPort("camera.X_WC").Eval(context)


def _target(phantom, scenario, vessel="cystic_duct"):
    X = X_WP(scenario)
    line = X.multiply(np.asarray(phantom.vessels[vessel].centreline, float).T).T
    c = X.multiply(np.asarray(phantom.target_centres[vessel], float))
    i = int(np.clip(np.argmin(np.linalg.norm(line - c, axis=1)), 1, len(line) - 2))
    return clip_pose_through_trocar(line[i], line[i + 1] - line[i - 1], X_WR(scenario))


@pytest.fixture(scope="module")
def bench():
    scenario = LoadScenario(scenario_name="Sim")
    phantom = LoadScenarioPhantom(scenario)
    X_WT = _target(phantom, scenario)
    # The rod: 6 mm across, 60 mm long, across the shaft's line 40 mm before the clip pose.
    p, z = X_WT.translation(), X_WT.rotation().matrix()[:, 2]
    w = np.cross(z, [0.0, 0.0, 1.0])
    w /= np.linalg.norm(w)
    c = p - 0.04 * z
    ends_P = X_WP(scenario).inverse().multiply(np.stack([c - 0.03 * w, c + 0.03 * w]).T).T
    meshes = dict(phantom.meshes)
    meshes["other"] = list(meshes.get("other", [])) + [tube(ends_P, 0.003, name="rod")]
    with_rod = dataclasses.replace(phantom, meshes=meshes)
    free, X_WC = _capture(scenario, phantom)
    rod, _ = _capture(scenario, with_rod)
    plant, _, _ = MakePandaPlant()
    planner = ClipPlanner(plant, X_WR(scenario), scenario.planner)
    return dict(scenario=scenario, phantom=phantom, X_WT=X_WT, raw_free=free, raw_rod=rod, X_WC=X_WC,
                planner=planner, truth=ShaftClearance(phantom, X_WP(scenario)))


def _plan(planner, query, X_WT, cloud, request_id=1):
    return run_request(planner, query, PlanRequest(request_id, "clip", Q_HOME, "cystic_duct", 1, X_WT,
                                                   cloud=cloud)).plan


def test_the_cloud_check_alone_refuses_the_rod_that_the_phantom_meshes_do_not_know(bench):
    s = bench["scenario"]
    cloud_rod = cloud_from_points(bench["raw_rod"], bench["X_WC"], s.preprocess)
    cloud_free = cloud_from_points(bench["raw_free"], bench["X_WC"], s.preprocess)
    assert cloud_rod.ok and len(cloud_rod.points) > len(cloud_free.points)
    query = CloudClearance(X_WR(s), s.planner.cloud, check=bench["truth"])
    free = _plan(bench["planner"], query, bench["X_WT"], cloud_free)
    assert free.ok, free.reason
    v = free.verification
    assert v["clearance_source"] == "cloud" and v["min_clearance_m"] > s.planner.min_clearance_m
    assert abs(v["min_clearance_m"] - v["check_clearance_m"]) <= AGREEMENT_M, v
    refused = _plan(bench["planner"], CloudClearance(X_WR(s), s.planner.cloud), bench["X_WT"], cloud_rod, 2)
    assert not refused.ok and refused.reason.startswith("collision: shaft clearance"), refused.reason
    assert "from the cloud" in refused.reason
    # The phantom-mesh check alone passes the same plan: the rod is the camera's only.
    assert _plan(bench["planner"], bench["truth"], bench["X_WT"], cloud_rod, 3).ok


def test_the_same_capture_replayed_on_the_hardware_diagram_gives_the_same_verdict(bench, tmp_path):
    import open3d as o3d

    from lapclip.diagrams.procedure import MakeClipPositioningDiagram

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(bench["raw_rod"].astype(np.float64)))
    assert o3d.io.write_point_cloud(str(tmp_path / "capture.ply"), pcd)
    hw = LoadScenario(scenario_name="Hardware", data=f"{{hardware: {{lcm_bus: default, cloud_dir: '{tmp_path}'}}}}")
    built = MakeClipPositioningDiagram(hw, hardware=True, lcm=DrakeLcm("memq://"))
    context = built.diagram.CreateDefaultContext()
    st = built.station.GetMyContextFromRoot(context)
    X_WC = built.station.GetOutputPort("camera.X_WC").Eval(st)
    np.testing.assert_allclose(X_WC.GetAsMatrix4(), bench["X_WC"].GetAsMatrix4(), atol=1e-12)
    raw = np.asarray(built.station.GetOutputPort("camera.point_cloud").Eval(st).xyzs()).T
    cloud_hw = cloud_from_points(raw, X_WC, hw.preprocess)
    cloud_sim = cloud_from_points(bench["raw_rod"], bench["X_WC"], bench["scenario"].preprocess)
    np.testing.assert_array_equal(cloud_hw.points, cloud_sim.points)
    query = built.gate.worker.scene_query
    assert isinstance(query, CloudClearance) and query.check is None   # no phantom on the arm
    plan = _plan(built.planner, query, bench["X_WT"], cloud_hw)
    assert not plan.ok and plan.reason.startswith("collision: shaft clearance") and "from the cloud" in plan.reason
