"""Tests of AddPhantomGeometry: rendering labels/depth with a tiny RgbdSensor diagram, proximity."""

import numpy as np
import pytest
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
    SceneGraph,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from lapclip.models.phantom.builder import build_phantom
from lapclip.models.phantom.config import PhantomBuilderConfig
from lapclip.models.phantom.scene import AddPhantomGeometry, clip_mesh
from lapclip.systems.geometry import project_onto_polyline
from lapclip.systems.types import ARTERY_OTHER, BACKGROUND, DUCT_OTHER, FAT, GALLBLADDER, render_labels_to_classes

X_WP = RigidTransform([0.55, 0.0, 0.0])  # bench layout
EYE_W = np.array([1.50, 0.25, 0.95])
LOOK_W = np.array([0.60, 0.0, 0.04])
W, H, F = 240, 180, 2750.0  # a window of the bench camera's focal length around the phantom


def look_at(eye, target):
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return RigidTransform(RotationMatrix(np.stack([x, np.cross(z, x), z], axis=1)), eye)


def render(phantom, eye=EYE_W, target=LOOK_W, **kwargs):
    builder = DiagramBuilder()
    sg = builder.AddSystem(SceneGraph())
    sg.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    ids = AddPhantomGeometry(sg, phantom, X_WP, **kwargs)
    core = RenderCameraCore("vtk", CameraInfo(W, H, F, F, W / 2 - 0.5, H / 2 - 0.5), ClippingRange(0.05, 3.0),
                            RigidTransform())
    X_WC = look_at(eye, target)
    sensor = builder.AddSystem(RgbdSensor(sg.world_frame_id(), X_WC, ColorRenderCamera(core, False),
                                          DepthRenderCamera(core, DepthRange(0.1, 2.5))))
    builder.Connect(sg.get_query_output_port(), sensor.query_object_input_port())
    diagram = builder.Build()
    ctx = diagram.CreateDefaultContext()
    sctx = sensor.GetMyContextFromRoot(ctx)
    label = sensor.label_image_output_port().Eval(sctx).data[..., 0].copy()
    depth = sensor.depth_image_32F_output_port().Eval(sctx).data[..., 0].copy()
    return ids, label, depth, X_WC, (diagram, sg, ctx)


@pytest.fixture(scope="module")
def phantom():
    return build_phantom(2, "phantom", n_clips=2)


@pytest.fixture(scope="module")
def rendered(phantom):
    return render(phantom)


def test_label_image_contains_phantom_classes(rendered):
    ids, label, _, _, _ = rendered
    assert set(ids) == {BACKGROUND, GALLBLADDER, FAT, DUCT_OTHER, ARTERY_OTHER}
    classes = render_labels_to_classes(label)
    present = set(np.unique(classes).tolist())
    assert present == set(ids)  # every class of the phantom is seen from the bench camera
    for c in (DUCT_OTHER, ARTERY_OTHER):
        assert np.sum(classes == c) > 30


def test_depth_of_vessel_pixels_lies_on_the_vessel(phantom, rendered):
    _, label, depth, X_WC, _ = rendered
    classes = render_labels_to_classes(label)
    X_PC = X_WP.inverse() @ X_WC
    for c, name in ((DUCT_OTHER, "cystic_duct"), (ARTERY_OTHER, "cystic_artery")):
        v, u = np.nonzero(classes == c)
        z = depth[v, u]
        assert np.all(np.isfinite(z))
        p_C = np.stack([(u - (W / 2 - 0.5)) * z / F, (v - (H / 2 - 0.5)) * z / F, z], axis=1)
        p_P = (X_PC.rotation().matrix() @ p_C.T).T + X_PC.translation()
        _, dist = project_onto_polyline(p_P, phantom.vessels[name].centreline)
        r = phantom.vessels[name].radius
        # Surface points: at the radius (tessellation and pixel-centre sampling: < 0.3 mm off).
        assert np.median(np.abs(dist - r)) < 3e-4
        assert np.max(dist) < r + 2e-3


def test_in_memory_and_file_meshes_render_the_same(tmp_path, phantom):
    from lapclip.models.phantom.phantom import load_phantom, write_phantom
    write_phantom(phantom, tmp_path)
    loaded = load_phantom(tmp_path)
    assert loaded.source_dir == tmp_path
    _, label_file, _, _, _ = render(loaded, mesh_dir=tmp_path)
    _, label_mem, _, _, _ = render(build_phantom(2, "phantom", n_clips=2))
    assert np.mean(label_file == label_mem) > 0.999


def test_proximity_primitives_follow_the_vessels(phantom, rendered):
    _, _, _, _, (diagram, sg, ctx) = rendered
    query = sg.get_query_output_port().Eval(sg.GetMyContextFromRoot(ctx))
    inspector = query.inspector()
    v = phantom.vessels["cystic_duct"]
    # On the centreline the nearest proximity geometry is the vessel, about one radius deep.
    for p in v.centreline[5:-5:7]:
        p_W = X_WP.multiply(p)
        dists = query.ComputeSignedDistanceToPoint(p_W, threshold=0.01)
        names = [inspector.GetName(d.id_G) for d in dists]
        duct = [d.distance for d, n in zip(dists, names) if "/cystic_duct/" in n]
        assert duct and min(duct) == pytest.approx(-v.radius, abs=2e-4)
    # The middle of the ring is free (the tool passes through it), its rim is not.
    config = PhantomBuilderConfig()
    p_PR = np.asarray(config.trocar_p_P)
    centre = X_WP.multiply(p_PR)
    assert not [d for d in query.ComputeSignedDistanceToPoint(centre, threshold=0.02) if d.distance < 0.02]
    rim = X_WP.multiply(p_PR + [config.ring_radii[0], 0.0, 0.0])
    assert any(d.distance < 0 for d in query.ComputeSignedDistanceToPoint(rim, threshold=0.0))


def test_clip_mesh_is_exported():
    lo, hi = clip_mesh().bounds()
    assert hi[0] - lo[0] == pytest.approx(0.0065)


def test_liver_and_gallbladder_proximity_leave_the_vessels_free():
    # Seeds whose gallbladder's principal-axis ellipsoid would swallow part of a vessel.
    for seed in (3, 11):
        phantom = build_phantom(seed, "phantom")
        builder = DiagramBuilder()
        sg = builder.AddSystem(SceneGraph())
        AddPhantomGeometry(sg, phantom, X_WP)
        diagram = builder.Build()
        ctx = diagram.CreateDefaultContext()
        query = sg.get_query_output_port().Eval(sg.GetMyContextFromRoot(ctx))
        inspector = query.inspector()
        n_checked = 0
        for v in phantom.vessels.values():
            s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(v.centreline, axis=0), axis=1))])
            for p in v.centreline[s > 0.015]:
                for d in query.ComputeSignedDistanceToPoint(X_WP.multiply(p), threshold=v.radius + 5e-4):
                    name = inspector.GetName(d.id_G)
                    assert "/liver/" not in name and "/gallbladder/" not in name, (seed, v.name, name)
                n_checked += 1
        assert n_checked > 60
        # The gallbladder still has a proximity ellipsoid around its middle.
        middle = phantom.meshes["gallbladder"][0].vertices.mean(axis=0)
        names = [inspector.GetName(d.id_G) for d in query.ComputeSignedDistanceToPoint(X_WP.multiply(middle))]
        assert any("/gallbladder/" in n for n in names)


def test_user_phantom_with_ply_vessel_renders(tmp_path, phantom):
    import json

    from lapclip.models.phantom.phantom import load_phantom, write_phantom
    write_phantom(phantom, tmp_path)
    m = phantom.meshes["cystic_duct"][0]
    header = (f"ply\nformat ascii 1.0\nelement vertex {len(m.vertices)}\nproperty float x\nproperty float y\n"
              f"property float z\nelement face {len(m.faces)}\n"
              "property list uchar int vertex_indices\nend_header\n")
    body = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in m.vertices)
    body += "".join(f"3 {a} {b} {c}\n" for a, b, c in m.faces)
    (tmp_path / "duct.obj").unlink()
    (tmp_path / "duct_ct.ply").write_text(header + body)
    doc = json.loads((tmp_path / "phantom.json").read_text())
    doc["meshes"]["cystic_duct"] = ["duct_ct.ply"]
    (tmp_path / "phantom.json").write_text(json.dumps(doc))
    user = load_phantom(tmp_path)
    assert user.meshes["cystic_duct"][0].source.suffix == ".ply"
    _, label, _, _, _ = render(user)
    assert np.sum(render_labels_to_classes(label) == DUCT_OTHER) > 30
