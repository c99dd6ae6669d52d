"""PointCloudSource and FileCloudSource: ports, triggered captures, bad-input statuses."""

import numpy as np
import open3d as o3d
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.perception import PointCloud
from pydrake.systems.analysis import Simulator

from lapclip.systems.pointcloud.config import PreprocessConfig
from lapclip.systems.pointcloud.samples import make_sample, write_sample
from lapclip.systems.pointcloud.source import FileCloudSource, PointCloudSource
from lapclip.systems.types import Cloud

CFG = PreprocessConfig(crop_frame="C", crop_min=[-0.5, -0.5, 0.1], crop_max=[0.5, 0.5, 1.0],
                       remove_plane=False)


def _drake_cloud(xyz):
    pc = PointCloud(len(xyz))
    pc.mutable_xyzs()[:] = np.asarray(xyz, np.float32).T
    return pc


def _surface(n=60):
    g = np.linspace(-0.05, 0.05, n)
    xx, yy = np.meshgrid(g, g)
    return np.column_stack([xx.ravel(), yy.ravel(), 0.5 + 0.2 * xx.ravel() ** 2])


def test_ports():
    s = PointCloudSource(CFG)
    assert [s.get_input_port(i).get_name() for i in range(s.num_input_ports())] == [
        "point_cloud", "X_WC", "capture_request"]
    assert [s.get_output_port(i).get_name() for i in range(s.num_output_ports())] == ["cloud", "status"]
    ctx = s.CreateDefaultContext()
    assert s.GetOutputPort("cloud").Eval(ctx).capture_id == -1
    assert "waiting" in s.GetOutputPort("status").Eval(ctx)


def test_empty_and_nan_clouds_give_a_reason():
    s = PointCloudSource(CFG)
    ctx = s.CreateDefaultContext()
    s.GetInputPort("point_cloud").FixValue(ctx, AbstractValue.Make(PointCloud(0)))
    s.ExecuteForcedEvents(ctx)
    cloud = s.GetOutputPort("cloud").Eval(ctx)
    assert isinstance(cloud, Cloud) and not cloud.ok and "no points" in cloud.reason
    assert "capture 0" in s.GetOutputPort("status").Eval(ctx)
    s.GetInputPort("point_cloud").FixValue(ctx, AbstractValue.Make(_drake_cloud(np.full((5, 3), np.nan))))
    s.ExecuteForcedEvents(ctx)
    cloud = s.GetOutputPort("cloud").Eval(ctx)
    assert cloud.capture_id == 1 and "NaN" in cloud.reason
    # all points outside the crop box
    s.GetInputPort("point_cloud").FixValue(ctx, AbstractValue.Make(_drake_cloud(_surface() + [0, 0, 5])))
    s.ExecuteForcedEvents(ctx)
    assert "crop box" in s.GetOutputPort("cloud").Eval(ctx).reason


def test_capture_on_request_in_a_simulation():
    s = PointCloudSource(CFG, poll_period_s=0.01)
    ctx = s.CreateDefaultContext()
    xyz = np.vstack([_surface(), np.full((3, 3), np.nan)])
    X_WC = RigidTransform(RotationMatrix.MakeXRotation(np.pi), [0.5, 0, 0.6])
    s.GetInputPort("point_cloud").FixValue(ctx, AbstractValue.Make(_drake_cloud(xyz)))
    s.GetInputPort("X_WC").FixValue(ctx, AbstractValue.Make(X_WC))
    req = s.GetInputPort("capture_request").FixValue(ctx, AbstractValue.Make(0))
    sim = Simulator(s, ctx)
    sim.AdvanceTo(0.05)
    assert s.GetOutputPort("cloud").Eval(ctx).capture_id == -1   # no request yet
    req.GetMutableData().set_value(1)
    sim.AdvanceTo(0.1)
    cloud = s.GetOutputPort("cloud").Eval(ctx)
    assert cloud.ok and cloud.capture_id == 0 and 0.05 <= cloud.time <= 0.1
    assert 500 < len(cloud.points) < 3600 and cloud.points.dtype == np.float32   # 3 mm voxels of 10 cm
    assert np.allclose(cloud.X_WC.GetAsMatrix4(), X_WC.GetAsMatrix4())
    sim.AdvanceTo(0.2)
    assert s.GetOutputPort("cloud").Eval(ctx).capture_id == 0       # same request: no new capture
    req.GetMutableData().set_value(2)
    sim.AdvanceTo(0.25)
    assert s.GetOutputPort("cloud").Eval(ctx).capture_id == 1


def test_a_poll_without_a_new_request_says_it_did_nothing():
    """An idle poll leaves the state (and every cache downstream of it) alone: Drake skips its apply."""
    from pydrake.systems.framework import EventStatus

    s = PointCloudSource(CFG, poll_period_s=0.01)
    ctx = s.CreateDefaultContext()
    s.GetInputPort("point_cloud").FixValue(ctx, AbstractValue.Make(_drake_cloud(_surface())))
    s.GetInputPort("X_WC").FixValue(ctx, AbstractValue.Make(RigidTransform([0.5, 0, 0.6])))
    req = s.GetInputPort("capture_request").FixValue(ctx, AbstractValue.Make(0))
    severity = lambda: s._on_poll(ctx, ctx.Clone().get_mutable_state()).severity()  # noqa: E731
    assert severity() == EventStatus.Severity.kSucceeded       # the counter's first value is remembered
    Simulator(s, ctx).AdvanceTo(0.02)
    assert severity() == EventStatus.Severity.kDidNothing
    assert s.GetOutputPort("cloud").Eval(ctx).capture_id == -1
    req.GetMutableData().set_value(1)
    assert severity() == EventStatus.Severity.kSucceeded       # a new request: a capture


def test_periodic_capture():
    s = PointCloudSource(CFG, period_s=0.1)
    ctx = s.CreateDefaultContext()
    s.GetInputPort("point_cloud").FixValue(ctx, AbstractValue.Make(_drake_cloud(_surface())))
    Simulator(s, ctx).AdvanceTo(0.35)
    assert s.GetOutputPort("cloud").Eval(ctx).capture_id == 3     # t = 0, 0.1, 0.2, 0.3


def test_file_source_replays_ply_and_samples(tmp_path):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_surface() * 1000.0))
    o3d.io.write_point_cloud(str(tmp_path / "a.ply"), pcd)
    d = make_sample(_surface()[:100], np.arange(100) % 3, np.eye(4), [1] * 6, "real", 0)
    write_sample(tmp_path / "sample_000000.npz", d)
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nend_header\n")
    src = FileCloudSource([tmp_path / "a.ply", tmp_path / "sample_000000.npz", tmp_path / "bad.ply"],
                          CFG, units="mm")
    assert [src.get_output_port(i).get_name() for i in range(2)] == ["cloud", "status"]
    ctx = src.CreateDefaultContext()
    src.ExecuteForcedEvents(ctx)
    c0 = src.GetOutputPort("cloud").Eval(ctx)
    assert c0.ok and 500 < len(c0.points) < 3600 and np.all(np.abs(c0.points[:, 2] - 0.5) < 0.01)
    src.ExecuteForcedEvents(ctx)
    c1 = src.GetOutputPort("cloud").Eval(ctx)
    assert c1.ok and len(c1.points) == 100 and np.array_equal(c1.labels, d["labels"])
    src.ExecuteForcedEvents(ctx)
    c2 = src.GetOutputPort("cloud").Eval(ctx)
    assert not c2.ok and "bad.ply" in c2.reason
    src.ExecuteForcedEvents(ctx)
    assert "replayed" in src.GetOutputPort("cloud").Eval(ctx).reason
