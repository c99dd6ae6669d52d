"""The live Meshcat scene's parts (diagrams/procedure_parts.py): the arm at its measured pose (hardware) and a
view that holds the trocar, the shaft above it and the targets."""

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from lapclip.diagrams.procedure_parts import MESHCAT_FOV_DEG, AddMeasuredArm, look_at_phantom, view_points
from lapclip.diagrams.scenario import LoadScenario


def _link_transform(meshcat, q):
    b = DiagramBuilder()
    src = b.AddSystem(ConstantVectorSource(np.asarray(q, float)))
    AddMeasuredArm(b, meshcat, src.get_output_port(), SCENARIO)
    sim = Simulator(b.Build())
    sim.AdvanceTo(0.05)
    path = next(p for p in ("/drake/measured_arm/panda/panda_link7", "/drake/measured_arm/panda_link7")
                if meshcat.HasPath(p))
    return meshcat._GetPackedTransform(path)


SCENARIO = LoadScenario(scenario_name="OneClip")


def test_the_measured_arm_is_drawn_where_the_joints_put_it():
    q = np.asarray(SCENARIO.robot.q_home, float)
    home = _link_transform(Meshcat(), q)
    moved = _link_transform(Meshcat(), q + [0.3, 0, 0, 0, 0, 0, 0])
    assert home and moved and home != moved


def test_the_view_holds_the_trocar_the_shaft_above_it_and_the_targets():
    meshcat = Meshcat()
    look_at_phantom(meshcat, None, SCENARIO)
    pts = view_points(None, SCENARIO)
    p_WR = np.asarray(SCENARIO.trocar.position, float)
    assert any(np.allclose(p, p_WR) for p in pts) and max(p[2] for p in pts) > p_WR[2] + 0.05
    # The camera from look_at_phantom's rule: every point within the field of view's cone.
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    from lapclip.systems.pointcloud.camera import camera_pose

    d = camera_pose(SCENARIO.camera).translation() - centre
    radius = max(np.linalg.norm(pts - centre, axis=1)) * 1.15
    eye = centre + radius / np.sin(np.radians(MESHCAT_FOV_DEG / 2)) * d / np.linalg.norm(d)
    axis = (centre - eye) / np.linalg.norm(centre - eye)
    for p in pts:
        v = p - eye
        assert np.degrees(np.arccos(v @ axis / np.linalg.norm(v))) < MESHCAT_FOV_DEG / 2
    assert np.linalg.norm(eye - centre) < 0.5   # close enough that the jaws and the vessels are not specks
