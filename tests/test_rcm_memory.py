"""The RcmController's memory in its context (rcm/memory.py): ControllerMemory <-> MemoryCodec's vector."""

from types import SimpleNamespace as Plan  # the codec holds any plan object by identity

import numpy as np
import pytest

from lapclip.systems.rcm.memory import ControllerMemory, MemoryCodec


def _memory(plan) -> ControllerMemory:
    return ControllerMemory(initialized=True, q_cmd=np.arange(7.0), v_cmd=np.linspace(-0.1, 0.1, 7),
                            mode="executing", plan=plan, plan_id=plan.plan_id, t_start=1.25,
                            done_plan_id="clip-a", refused_plan_id="clip-b", reason="plan clip-c waits",
                            phase="insert", progress=0.5, rcm_error_m=1e-4, tracking_error_m=float("nan"),
                            tracking_error_rad=2e-3, solver="solved", q_meas_last=np.full(7, 0.3),
                            stale_count=3, rcm_error_measured_m=2e-4, max_rcm_error_m=5e-4)


def test_round_trip_keeps_every_field_and_the_plan_object():
    codec = MemoryCodec()
    plan = Plan(plan_id="clip-x")
    m = _memory(plan)
    vec = codec.pack(m)
    assert vec.shape == (MemoryCodec.size,) and vec.dtype == float
    back = codec.unpack(m.q_cmd, vec)
    assert back.plan is plan
    for name, value in vars(m).items():
        got = getattr(back, name)
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(got, value)
            assert got is not value
        elif isinstance(value, float) and np.isnan(value):
            assert np.isnan(got)
        else:
            assert got == value and type(got) is type(value), name
    assert repr(codec.status(vec)) == repr(m.status())     # (repr: NaN fields compare equal)
    idle = ControllerMemory()
    assert repr(codec.status(codec.pack(idle))) == repr(idle.status())
    # The same strings and plan give the same numbers; a new one gets a new handle.
    np.testing.assert_array_equal(codec.pack(back), vec)
    other = codec.pack(_memory(Plan(plan_id="clip-y")))
    assert not np.array_equal(other, vec)


def test_a_plan_let_go_and_a_wrong_vector_are_clear_errors():
    codec = MemoryCodec(max_plans=2)
    first = codec.pack(_memory(Plan(plan_id="p0")))
    for i in (1, 2):
        codec.pack(_memory(Plan(plan_id=f"p{i}")))
    with pytest.raises(ValueError, match="no longer held"):
        codec.unpack(np.zeros(7), first)
    with pytest.raises(ValueError, match="shape"):
        codec.unpack(np.zeros(7), first[:-1])
    assert codec.unpack(np.zeros(7), codec.pack(ControllerMemory())).plan is None
