"""ShieldConfig: the paper's defaults, validation that names the field and the limit, broadcasting, and
static-argument use under `jax.jit`."""

from __future__ import annotations

import dataclasses
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from paco_jax.config import DEFAULT_CONFIG, NUM_AXES, ShieldConfig


def six(value):
    return (float(value),) * NUM_AXES


# ------------------------------------------------------------------------------------------- defaults

def test_default_timing_matches_the_paper_table():
    config = ShieldConfig()
    assert config.control_rate_hz == 250.0
    assert config.dt_s == pytest.approx(0.004, rel=1e-15)
    assert config.service_timeout_s == 0.20  # OpenVLA service timeout
    assert config.stale_proposal_s == 0.30  # stale VLA proposal
    assert config.stale_wrench_s == 0.05  # stale force/torque sample
    assert config.stale_command_s == 0.30  # stale compliance command


def test_default_parameter_boxes_and_margin_match_the_paper_table():
    config = ShieldConfig()
    assert (config.mass_min, config.mass_max) == (six(0.1), six(10.0))
    assert (config.damping_min, config.damping_max) == (six(5.0), six(500.0))
    assert (config.stiffness_min, config.stiffness_max) == (six(0.0), six(2000.0))
    assert config.d_margin == 2.0


def test_default_tank_matches_the_paper_table():
    config = ShieldConfig()
    assert (config.tank_min, config.tank_max) == (0.5, 20.0)
    assert config.tank_initial == 10.0
    assert config.alpha == 1.2


def test_default_governor_thresholds_and_velocity_scales_match_the_runtime_gate_appendix():
    config = ShieldConfig()
    assert (config.soft_lateral_force_n, config.hard_lateral_force_n) == (15.0, 25.0)
    assert (config.soft_torque_nm, config.hard_torque_nm) == (1.0, 2.0)
    assert config.lateral_impulse_ns == 6.0
    assert config.torque_impulse_nms == 1.2
    assert config.impact_rate_n_per_s == 6000.0
    assert config.soft_velocity_scale == 0.40
    assert config.impact_velocity_scale == 0.30
    # The hard-stop scale 0 is not configurable; tests/test_governor.py checks STOP and HOLD apply 0.


def test_default_config_is_the_module_default_and_runs_the_full_pipeline():
    assert DEFAULT_CONFIG == ShieldConfig()
    assert (DEFAULT_CONFIG.enable_gate, DEFAULT_CONFIG.enable_box, DEFAULT_CONFIG.enable_margin,
            DEFAULT_CONFIG.enable_tank) == (True, True, True, True)


def test_default_recovery_and_hold_targets_lie_inside_the_boxes():
    config = ShieldConfig()
    for prefix in ("recovery", "hold"):
        for quantity in ("mass", "damping", "stiffness"):
            values = getattr(config, f"{prefix}_{quantity}")
            low, high = getattr(config, f"{quantity}_min"), getattr(config, f"{quantity}_max")
            assert all(lo <= v <= hi for v, lo, hi in zip(values, low, high)), (prefix, quantity)


# ----------------------------------------------------------------------------------------- validation

NAN, INF = float("nan"), float("inf")

# (changes, field named in the message, limit named in the message)
BAD_VALUES = [
    # A2: margin feasibility, D_min >= d_margin.
    (dict(damping_min=1.0), "damping_min[0]", ">= d_margin = 2.0"),
    (dict(d_margin=6.0), "damping_min[0]", ">= d_margin = 6.0"),
    (dict(d_margin=-1.0), "d_margin", ">= 0"),
    # A2: positive mass and damping boxes, nonnegative stiffness box.
    (dict(mass_min=0.0), "mass_min[0]", "> 0"),
    (dict(mass_min=-0.5), "mass_min[0]", "> 0"),
    (dict(mass_min=(0.1, 0.1, 0.1, 0.1, 0.1, -0.5)), "mass_min[5]", "> 0"),
    (dict(damping_min=0.0, d_margin=0.0), "damping_min[0]", "> 0"),
    (dict(stiffness_min=-1.0), "stiffness_min[0]", ">= 0"),
    (dict(stiffness_min=(0, 0, 0, -1e-9, 0, 0)), "stiffness_min[3]", ">= 0"),
    # Box upper bounds below lower bounds.
    (dict(mass_max=0.05), "mass_max[0]", ">= mass_min[0] = 0.1"),
    (dict(damping_max=4.0), "damping_max[0]", ">= damping_min[0] = 5.0"),
    (dict(stiffness_max=-1.0), "stiffness_max[0]", ">= stiffness_min[0] = 0.0"),
    # Tank.
    (dict(alpha=0.99), "alpha", ">= 1"),
    (dict(tank_initial=25.0), "tank_initial", "inside the tank [0.5, 20.0]"),
    (dict(tank_initial=0.4), "tank_initial", "inside the tank [0.5, 20.0]"),
    (dict(tank_max=0.5), "tank_max", "> tank_min = 0.5"),
    (dict(tank_max=0.4, tank_initial=0.45), "tank_max", "> tank_min = 0.5"),
    (dict(tank_min=-0.1), "tank_min", ">= 0"),
    # Recovery and hold targets outside the box.
    (dict(recovery_mass=20.0), "recovery_mass[0]", "inside the box [0.1, 10.0]"),
    (dict(recovery_damping=600.0), "recovery_damping[0]", "inside the box [5.0, 500.0]"),
    (dict(recovery_stiffness=(300, 300, 300, 10, 10, -1)), "recovery_stiffness[5]", "inside the box [0.0, 2000.0]"),
    (dict(hold_mass=0.05), "hold_mass[0]", "inside the box [0.1, 10.0]"),
    (dict(hold_damping=1.0), "hold_damping[0]", "inside the box [5.0, 500.0]"),
    (dict(hold_stiffness=3000.0), "hold_stiffness[0]", "inside the box [0.0, 2000.0]"),
    (dict(damping_max=100.0), "recovery_damping[0]", "inside the box [5.0, 100.0]"),
    # Velocity scales and rates.
    (dict(soft_velocity_scale=1.5), "soft_velocity_scale", "in [0, 1]"),
    (dict(impact_velocity_scale=-0.1), "impact_velocity_scale", "in [0, 1]"),
    (dict(retreat_velocity_scale=2.0), "retreat_velocity_scale", "in [0, 1]"),
    (dict(recovery_rate=0.0), "recovery_rate", "in (0, 1]"),
    (dict(hold_rate=1.5), "hold_rate", "in (0, 1]"),
    # Governor thresholds.
    (dict(hard_lateral_force_n=10.0), "hard_lateral_force_n", ">= soft_lateral_force_n = 15.0"),
    (dict(hard_torque_nm=0.5), "hard_torque_nm", ">= soft_torque_nm = 1.0"),
    (dict(soft_lateral_force_n=0.0), "soft_lateral_force_n", "> 0"),
    (dict(impact_rate_n_per_s=-1.0), "impact_rate_n_per_s", "> 0"),
    (dict(lateral_impulse_ns=0.0), "lateral_impulse_ns", "> 0"),
    (dict(impulse_window_s=0.0), "impulse_window_s", "> 0"),
    (dict(soft_dwell_s=-0.1), "soft_dwell_s", ">= 0"),
    # Timing.
    (dict(control_rate_hz=0.0), "control_rate_hz", "> 0"),
    (dict(service_timeout_s=0.0), "service_timeout_s", "> 0"),
    (dict(stale_proposal_s=-0.3), "stale_proposal_s", "> 0"),
    (dict(stale_wrench_s=0.0), "stale_wrench_s", "> 0"),
    (dict(stale_command_s=0.001), "stale_command_s", ">= the control period 0.004"),
    # State limits and envelope pads.
    (dict(position_limit=0.0), "position_limit[0]", "> 0"),
    (dict(velocity_limit=(1, 1, 1, 3, -3, 3)), "velocity_limit[4]", "> 0"),
    (dict(velocity_pad=-1e-3), "velocity_pad[0]", ">= 0"),
    # Stages and switches.
    (dict(num_stages=0), "num_stages", "an integer >= 1"),
    (dict(num_stages=2.5), "num_stages", "an integer >= 1"),
    (dict(num_stages=True), "num_stages", "an integer >= 1"),
    (dict(binding_lock_stage=5), "binding_lock_stage", "an integer in [0, num_stages = 4]"),
    (dict(binding_lock_stage=-1), "binding_lock_stage", "an integer in [0, num_stages = 4]"),
    (dict(enable_gate=1), "enable_gate", "a bool"),
    (dict(enable_tank="yes"), "enable_tank", "a bool"),
]


def _case_id(case):
    changes = case[0]
    return ",".join(f"{k}={v!r}" for k, v in changes.items())


@pytest.mark.parametrize("changes, field, limit", BAD_VALUES, ids=[_case_id(c) for c in BAD_VALUES])
def test_each_bad_value_raises_value_error_naming_the_field_and_the_limit(changes, field, limit):
    with pytest.raises(ValueError) as error:
        ShieldConfig(**changes)
    message = str(error.value)
    assert f"ShieldConfig.{field}" in message, message
    assert limit in message, message


NONFINITE = [
    ("control_rate_hz", NAN), ("service_timeout_s", INF), ("stale_proposal_s", NAN), ("d_margin", NAN),
    ("alpha", INF), ("tank_max", INF), ("tank_initial", NAN), ("soft_lateral_force_n", NAN),
    ("hard_lateral_force_n", INF), ("hard_torque_nm", np.float32("inf")), ("impact_rate_n_per_s", INF),
    ("soft_dwell_s", INF), ("recovery_rate", NAN),
    ("mass_max", INF), ("damping_min", NAN), ("stiffness_max", (2000, 2000, 2000, 2000, 2000, INF)),
    ("recovery_damping", (150, 150, NAN, 150, 150, 150)), ("position_limit", -INF),
]


@pytest.mark.parametrize("field, value", NONFINITE, ids=[f"{f}={v!r}" for f, v in NONFINITE])
def test_non_finite_values_raise_value_error_naming_the_field(field, value):
    with pytest.raises(ValueError) as error:
        ShieldConfig(**{field: value})
    message = str(error.value)
    assert re.search(rf"ShieldConfig\.{field}(\[\d\])? must be finite", message), message


@pytest.mark.parametrize("value", [(0.1, 0.1), (0.1,) * 5, (0.1,) * 7, ()], ids=lambda v: f"{len(v)}_values")
def test_wrong_number_of_axis_values_raises_value_error_naming_the_field_and_count(value):
    with pytest.raises(ValueError, match=rf"ShieldConfig\.mass_min: expected a scalar or 6 values, got {len(value)}"):
        ShieldConfig(mass_min=value)


def test_replace_validates_again():
    with pytest.raises(ValueError, match=r"ShieldConfig\.alpha must be >= 1"):
        DEFAULT_CONFIG.replace(alpha=0.5)
    assert DEFAULT_CONFIG.replace(alpha=1.5).alpha == 1.5


def test_config_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULT_CONFIG.alpha = 2.0


def test_margin_feasibility_boundary_damping_min_equal_to_d_margin_is_allowed():
    config = ShieldConfig(damping_min=2.0, d_margin=2.0)
    assert config.damping_min == six(2.0)


# ---------------------------------------------------------------------------------------- broadcasting

@pytest.mark.parametrize("value", [3, 3.0, np.float64(3.0), np.float32(3.0), np.int64(3)],
                         ids=["int", "float", "np.float64", "np.float32", "np.int64"])
def test_scalar_axis_fields_broadcast_to_six_python_floats(value):
    config = ShieldConfig(mass_max=value)
    assert config.mass_max == six(3.0)
    assert all(type(v) is float for v in config.mass_max)


@pytest.mark.parametrize("value", [(1, 2, 3, 4, 5, 6), [1, 2, 3, 4, 5, 6], np.arange(1.0, 7.0)],
                         ids=["tuple", "list", "ndarray"])
def test_six_axis_values_become_a_tuple_of_floats(value):
    config = ShieldConfig(recovery_mass=value)
    assert config.recovery_mass == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert all(type(v) is float for v in config.recovery_mass)


def test_every_axis_field_has_six_entries_by_default():
    config = ShieldConfig()
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if isinstance(value, tuple):
            assert len(value) == NUM_AXES, field.name
            assert all(math.isfinite(v) for v in value), field.name


# ----------------------------------------------------------------------------------- hashable / static

def test_config_is_hashable_and_equal_configs_hash_equal():
    assert hash(ShieldConfig()) == hash(ShieldConfig())
    assert ShieldConfig(mass_min=0.1) == ShieldConfig(mass_min=(0.1,) * 6)
    assert hash(ShieldConfig(mass_min=0.1)) == hash(ShieldConfig(mass_min=(0.1,) * 6))
    assert ShieldConfig(alpha=1.5) != ShieldConfig()
    assert len({ShieldConfig(), ShieldConfig(), ShieldConfig(alpha=1.5)}) == 2


def test_config_works_as_a_jit_static_argument_and_a_changed_config_retraces():
    traces = []

    def upper_mass(config: ShieldConfig, x):
        traces.append(config)
        return jnp.minimum(x, jnp.asarray(config.mass_max, x.dtype))

    jitted = jax.jit(upper_mass, static_argnums=0)
    x = jnp.full(6, 50.0, jnp.float32)
    np.testing.assert_array_equal(jitted(ShieldConfig(), x), np.full(6, 10.0, np.float32))
    np.testing.assert_array_equal(jitted(ShieldConfig(), x), np.full(6, 10.0, np.float32))
    assert len(traces) == 1  # an equal config hits the cache
    np.testing.assert_array_equal(jitted(ShieldConfig(mass_max=20.0), x), np.full(6, 20.0, np.float32))
    assert len(traces) == 2
