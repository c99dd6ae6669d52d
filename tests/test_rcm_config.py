"""RCM configs load from YAML with yaml_load_typed (every field parsed at least once) and validate."""

import pytest
from pydrake.common.yaml import yaml_load_typed

from lapclip.systems.rcm.config import ControllerConfig, PlannerConfig


def test_defaults_load_from_empty_yaml():
    assert yaml_load_typed(schema=PlannerConfig, data="{}") == PlannerConfig()
    assert yaml_load_typed(schema=ControllerConfig, data="{}") == ControllerConfig()


def test_every_field_overrides():
    planner = yaml_load_typed(schema=PlannerConfig, data="""
standoff_m: 0.02
path_step_m: 0.005
velocity_margin: 0.7
tip_speed_near_tissue: 0.005
limits: {pan_max: 0.8, depth_max: 0.25}
qp: {task_weight: [2, 2, 2, 50, 50, 50], rcm_gain: 0.5}
""")
    assert planner.standoff_m == 0.02 and planner.path_step_m == 0.005
    assert planner.velocity_margin == 0.7 and planner.tip_speed_near_tissue == 0.005
    assert planner.limits.pan_max == 0.8 and planner.limits.depth_max == 0.25
    assert planner.limits.tilt_max == PlannerConfig().limits.tilt_max
    assert planner.qp.task_weight == [2, 2, 2, 50, 50, 50] and planner.qp.rcm_gain == 0.5
    ctrl = yaml_load_typed(schema=ControllerConfig, data="""
period_s: 0.002
kp_position: 10.0
max_rcm_error_m: 0.002
stale_steps: 50
qp: {centring_weight: 0.01}
""")
    assert ctrl.period_s == 0.002 and ctrl.kp_position == 10.0 and ctrl.max_rcm_error_m == 0.002
    assert ctrl.stale_steps == 50 and ctrl.qp.centring_weight == 0.01


def test_planner_search_settings_validate():
    PlannerConfig().validate()
    for bad, needle in ((dict(time_scaling="fast"), "time_scaling"), (dict(search_lane_joint=7), "search_lane_joint"),
                        (dict(search_step_m=0.0), "search_step_m"), (dict(search_lane_step_rad=-0.1), "lane_step")):
        with pytest.raises(ValueError, match=needle):
            PlannerConfig(**bad).validate()
