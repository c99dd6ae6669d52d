"""The Panda with the clip applier: loading, limits and named poses.

``AddPandaWithTool(plant)`` adds models/robot/panda.urdf and models/tool/clip_applier.sdf to a
MultibodyPlant, welds panda_link0 to the world (W = Panda base) and the clip applier to the flange
(panda_link8). Frames on the tool: ``clip_tip`` (T) and ``clip_shaft`` (S), see the SDF.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lapclip.models.robot.build_urdf import A_MAX, J_MAX, Q_MAX, Q_MIN, TAU_MAX, V_MAX

MODELS_DIR = Path(__file__).resolve().parent.parent
PANDA_URL = "package://lapclip/robot/panda.urdf"
TOOL_URL = "package://lapclip/tool/clip_applier.sdf"
TABLE_URL = "package://lapclip/scene/table.sdf"
TROCAR_URL = "package://lapclip/scene/trocar.sdf"

NUM_JOINTS = 7
JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))

# A comfortable start pose for the Sim bench: the shaft passes through the default trocar (the pose's one
# home is TrocarConfig / X_WR in diagrams/scenario.py; its z is tilted towards -x) with the tip
# 5 cm inside and the jaw normal (T y) along the vessels' general course (+x of W, made perpendicular
# to the shaft), every joint at least 1.15 rad from its limits. From here the clip spins of typical
# phantoms are small; all 36 targets of phantom seeds 0-5 plan successfully. Found with Drake's
# InverseKinematics; tests/test_robot_model.py checks it.
Q_HOME = np.array([-0.50565, 0.61187, 0.36214, -1.27421, 1.31734, 1.43095, 1.51158])


@dataclass(frozen=True)
class PandaLimits:
    """Joint limits of the Panda (docs/reference/panda-limits.md), SI units, arrays of shape (7,)."""

    q_min: np.ndarray = field(default_factory=lambda: np.array(Q_MIN))
    q_max: np.ndarray = field(default_factory=lambda: np.array(Q_MAX))
    v_max: np.ndarray = field(default_factory=lambda: np.array(V_MAX))
    a_max: np.ndarray = field(default_factory=lambda: np.array(A_MAX))
    j_max: np.ndarray = field(default_factory=lambda: np.array(J_MAX))
    tau_max: np.ndarray = field(default_factory=lambda: np.array(TAU_MAX))


def ConfigurePackageMap(parser) -> None:
    """Makes package://lapclip/... resolve to this package's models folder (also from a wheel)."""
    package_map = parser.package_map()
    if not package_map.Contains("lapclip"):
        package_map.AddPackageXml(str(MODELS_DIR / "package.xml"))


def AddModelsFromUrl(parser, url: str, *, collision: bool = True) -> list:
    """``parser.AddModels(url=url)``; with ``collision=False`` the model's <collision> elements are left out
    (a plant without collision geometry asks SceneGraph for no contact query at its steps). The models here
    use primitive shapes only, so the file's text loads the same from a string."""
    if collision:
        return parser.AddModels(url=url)
    path = Path(parser.package_map().ResolveUrl(url))
    text = re.sub(r"<collision\b.*?</collision>", "", path.read_text(), flags=re.S)
    return parser.AddModelsFromString(text, path.suffix[1:])


def AddPandaWithTool(plant, parser=None, *, with_tool: bool = True, collision: bool = True):
    """Adds the Panda (welded to the world at W) and the clip applier (welded to the flange).

    Args:
        collision: with their collision geometry (AddModelsFromUrl).

    Returns:
        (panda, tool) model instance indices; tool is None when with_tool is False.
    """
    from pydrake.multibody.parsing import Parser

    if parser is None:
        parser = Parser(plant)
    ConfigurePackageMap(parser)
    (panda,) = AddModelsFromUrl(parser, PANDA_URL, collision=collision)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("panda_link0", panda))
    tool = None
    if with_tool:
        (tool,) = AddModelsFromUrl(parser, TOOL_URL, collision=collision)
        plant.WeldFrames(plant.GetFrameByName("panda_link8", panda),
                         plant.GetFrameByName("clip_applier", tool))
    return panda, tool


def MakePandaPlant(time_step: float = 0.0):
    """A finalized MultibodyPlant with only the Panda and the tool (for controllers and planners)."""
    from pydrake.multibody.plant import MultibodyPlant

    plant = MultibodyPlant(time_step)
    panda, tool = AddPandaWithTool(plant)
    plant.Finalize()
    return plant, panda, tool
