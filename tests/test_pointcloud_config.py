"""The stage's configs load from YAML with pydrake's yaml_load_typed (as nested in the Scenario)."""

from pydrake.common.yaml import yaml_load_typed

from lapclip.systems.pointcloud.config import CameraConfig, NoiseConfig, PreprocessConfig


def test_defaults_and_overrides_load():
    cam = yaml_load_typed(schema=CameraConfig, data="{}")
    assert cam == CameraConfig() and cam.noise == NoiseConfig()
    cam = yaml_load_typed(schema=CameraConfig, data="""
width: 960
render_scale: 0.5
position: [1.4, 0.2, 0.9]
noise: {depth_sigma: 0.0002, enabled: false}
""")
    assert cam.width == 960 and cam.render_scale == 0.5 and cam.position == [1.4, 0.2, 0.9]
    assert cam.noise.depth_sigma == 0.0002 and not cam.noise.enabled and cam.fx == 2750.0
    pre = yaml_load_typed(schema=PreprocessConfig, data="""
crop_frame: C
crop_min: [-0.5, -0.4, 1.0]
outlier_neighbors: 30
plane_ransac_n: 3
voxel_size: 0.006
""")
    assert pre.crop_frame == "C" and pre.crop_min == [-0.5, -0.4, 1.0] and pre.voxel_size == 0.006
    assert pre.plane_ransac_n == 3 and pre.plane_distance == 0.01 and pre.outlier_std_ratio == 2.0
