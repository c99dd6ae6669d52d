"""Writes models/robot/panda.urdf from the published Panda kinematics, limits and identified inertias.

The numbers are those of docs/reference/panda-limits.md: the modified (Craig) DH table, the joint
limits of the Franka Control Interface documentation, and the dynamic parameters identified by Gaz et al.
(RA-L 2019). Run ``python -m lapclip.models.robot.build_urdf`` after changing a number; a test checks
that the committed URDF matches this script.

Collision geometry is a few capsules per link (good for distance queries); visuals are the same
capsules. Joint frames follow the DH convention: joint i's origin is RotX(alpha) TransX(a) TransZ(d).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

# (a, d, alpha) per joint, modified DH (docs/reference/panda-limits.md); the 8th row is the flange.
DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
    (0.0, 0.107, 0.0),
]
Q_MAX = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]
Q_MIN = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]
V_MAX = [2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100]
A_MAX = [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]
J_MAX = [7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]
TAU_MAX = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]

# Identified dynamic parameters (Gaz et al. 2019): mass (kg), centre of mass (m, link frame),
# inertia about the centre of mass (kg m^2: ixx, ixy, ixz, iyy, iyz, izz).
INERTIAL = [
    (4.970684, (3.875e-03, 2.081e-03, -0.1750), (0.70337, -1.39e-04, 6.772e-03, 0.70661, 1.9169e-02, 9.117e-03)),
    (0.646926, (-3.141e-03, -2.872e-02, 3.495e-03), (7.962e-03, -3.925e-03, 1.0254e-02, 2.811e-02, 7.04e-04, 2.5995e-02)),  # noqa: E501 (a table row)
    (3.228604, (2.7518e-02, 3.9252e-02, -6.6502e-02), (3.7242e-02, -4.761e-03, -1.1396e-02, 3.6155e-02, -1.2805e-02, 1.083e-02)),  # noqa: E501 (a table row)
    (3.587895, (-5.317e-02, 1.04419e-01, 2.7454e-02), (2.5853e-02, 7.796e-03, -1.332e-03, 1.9552e-02, 8.641e-03, 2.8323e-02)),  # noqa: E501 (a table row)
    (1.225946, (-1.1953e-02, 4.1065e-02, -3.8437e-02), (3.5549e-02, -2.117e-03, -4.037e-03, 2.9474e-02, 2.29e-04, 8.627e-03)),  # noqa: E501 (a table row)
    (1.666555, (6.0149e-02, -1.4117e-02, -1.0517e-02), (1.964e-03, 1.09e-04, -1.158e-03, 4.354e-03, 3.41e-04, 5.433e-03)),  # noqa: E501 (a table row)
    (7.35522e-01, (1.0517e-02, -4.252e-03, 6.1597e-02), (1.2516e-02, -4.28e-04, -1.196e-03, 1.0027e-02, -7.41e-04, 4.815e-03)),  # noqa: E501 (a table row)
]
# Base link (not identified; fixed to the world, so it does not affect the dynamics).
BASE_INERTIAL = (2.9, (-0.025, 0.0, 0.06), (0.02, 0.0, 0.0, 0.025, 0.0, 0.02))

# Capsules per link: (p_start, p_end, radius) in the link frame.
CAPSULES = {
    0: [((-0.04, 0.0, 0.03), (-0.04, 0.0, 0.12), 0.075)],
    1: [((0.0, 0.0, -0.19), (0.0, 0.0, -0.03), 0.065)],
    2: [((0.0, 0.0, -0.06), (0.0, 0.0, 0.06), 0.06), ((0.0, 0.0, 0.0), (0.0, -0.17, 0.0), 0.06)],
    3: [((0.0, 0.0, -0.15), (0.0, 0.0, -0.04), 0.06), ((0.0, 0.0, 0.0), (0.0825, 0.0, 0.0), 0.055)],
    4: [((0.0, 0.0, -0.05), (0.0, 0.0, 0.05), 0.06), ((0.0, 0.0, 0.0), (-0.0825, 0.12, 0.0), 0.055)],
    5: [((0.0, 0.0, -0.26), (0.0, 0.0, -0.09), 0.06), ((0.0, 0.06, -0.09), (0.0, 0.08, -0.02), 0.035)],
    6: [((0.0, 0.0, -0.03), (0.0, 0.0, 0.01), 0.05), ((0.0, 0.0, 0.0), (0.088, 0.0, 0.0), 0.045)],
    7: [((0.0, 0.0, -0.02), (0.0, 0.0, 0.08), 0.045)],
}


def _capsule_xml(p0, p1, r, kind: str, i: int) -> str:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    centre = (p0 + p1) / 2
    z = axis / length
    # Roll-pitch-yaw taking the capsule's z axis onto `axis` (no roll needed).
    pitch = math.atan2(math.hypot(z[0], z[1]), z[2])
    yaw = math.atan2(z[1], z[0])
    colour = '<material name="panda_white"><color rgba="0.92 0.92 0.92 1"/></material>' if kind == "visual" else ""
    return (f'    <{kind} name="{kind}_{i}">\n'
            f'      <origin xyz="{centre[0]:.6g} {centre[1]:.6g} {centre[2]:.6g}" rpy="0 {pitch:.9g} {yaw:.9g}"/>\n'
            f'      <geometry><capsule radius="{r}" length="{length:.6g}"/></geometry>{colour}\n'
            f'    </{kind}>\n')


def _link_xml(index: int, inertial) -> str:
    mass, com, (ixx, ixy, ixz, iyy, iyz, izz) = inertial
    s = f'  <link name="panda_link{index}">\n'
    s += (f'    <inertial>\n      <origin xyz="{com[0]} {com[1]} {com[2]}" rpy="0 0 0"/>\n'
          f'      <mass value="{mass}"/>\n'
          f'      <inertia ixx="{ixx}" ixy="{ixy}" ixz="{ixz}" iyy="{iyy}" iyz="{iyz}" izz="{izz}"/>\n'
          f'    </inertial>\n')
    for i, (p0, p1, r) in enumerate(CAPSULES.get(index, [])):
        s += _capsule_xml(p0, p1, r, "visual", i)
        s += _capsule_xml(p0, p1, r, "collision", i)
    return s + "  </link>\n"


def make_urdf() -> str:
    s = ('<?xml version="1.0"?>\n<!-- Generated by models/robot/build_urdf.py: edit that script, not this file. -->\n'
         '<robot name="panda" xmlns:drake="http://drake.mit.edu">\n')
    s += _link_xml(0, BASE_INERTIAL)
    for j in range(7):
        s += _link_xml(j + 1, INERTIAL[j])
    # The flange: a massless frame is not allowed in URDF; give it a tiny inertia.
    s += ('  <link name="panda_link8">\n    <inertial><mass value="0.001"/>'
          '<inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/></inertial>\n  </link>\n')
    for j, (a, d, alpha) in enumerate(DH):
        xyz = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
        xyz = tuple(0.0 if abs(v) < 1e-12 else v for v in xyz)
        origin = f'<origin xyz="{xyz[0]:.6g} {xyz[1]:.6g} {xyz[2]:.6g}" rpy="{alpha!r} 0 0"/>'
        if j < 7:
            s += (f'  <joint name="panda_joint{j + 1}" type="revolute">\n'
                  f'    <parent link="panda_link{j}"/>\n    <child link="panda_link{j + 1}"/>\n'
                  f'    {origin}\n    <axis xyz="0 0 1"/>\n'
                  f'    <limit lower="{Q_MIN[j]}" upper="{Q_MAX[j]}" velocity="{V_MAX[j]}" effort="{TAU_MAX[j]}"'
                  f' drake:acceleration="{A_MAX[j]}"/>\n'
                  f'    <dynamics damping="0.0" friction="0.0"/>\n  </joint>\n')
            s += (f'  <transmission name="panda_tran{j + 1}">\n'
                  f'    <type>transmission_interface/SimpleTransmission</type>\n'
                  f'    <joint name="panda_joint{j + 1}">'
                  '<hardwareInterface>PositionJointInterface</hardwareInterface></joint>\n'
                  f'    <actuator name="panda_motor{j + 1}"><mechanicalReduction>1</mechanicalReduction></actuator>\n'
                  f'  </transmission>\n')
        else:
            s += (f'  <joint name="panda_joint8" type="fixed">\n    <parent link="panda_link7"/>\n'
                  f'    <child link="panda_link8"/>\n    {origin}\n  </joint>\n')
    return s + "</robot>\n"


URDF_PATH = Path(__file__).with_name("panda.urdf")

if __name__ == "__main__":
    URDF_PATH.write_text(make_urdf())
    print(f"wrote {URDF_PATH.name}")
