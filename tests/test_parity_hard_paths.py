"""Parity of the numpy port with `paco_jax` on the hard paths, on unsnapped random values.

`tests/test_parity.py` snaps about two thirds of its `shield_step` rows onto a dyadic grid and keeps its
scanned sequences off margin-short proposals. Here nothing is snapped, and the draws aim at the hard
paths: margin-short mass jumps (damping raised inside the box, or the jump cut because the box cannot back
it), tank-limited steps (an empty or nearly empty tank, large mass and stiffness jumps: beta < 1), every
governor event and mode (forces around the soft, hard, impact and impulse thresholds, stale, future and
non-finite wrench stamps, holds that time out), recovery and latched candidates (stale, missing and
out-of-context proposals, caches of every age), and open-loop sequences of margin-short, tank-limited
proposals through `lax.scan` vs a numpy loop. Every configuration is covered, the new
`enable_tank_accounting=False` one included.

Asserted: integer and bool fields equal (no discrete decision differs: every gate reason, governor mode and
event, candidate kind, dt and termination flag), the same elements finite, and floats within the parity
tolerances of `tests/test_parity.py` (float64 1e-9, float32 1e-5 relative; 1e-9 / 5e-5 over sequences),
with its absolute floors for differences of large terms. Reported (`python tests/test_parity_hard_paths.py`
prints the table, as does `pytest -s`): per function, configuration and dtype, the worst relative error and
the worst error in ulps, and where they occur (`Stats` says relative to what).

Runtime: about 60 s on 2 CPU cores (mostly compiling `shield_step` under six configurations, twice).
"""

from __future__ import annotations

import functools
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hardware import admittance_np, energy_np, shield_np
from paco_jax import admittance as admittance_jax
from paco_jax import energy as energy_jax
from paco_jax import shield as shield_jax
from paco_jax.config import GovernorMode, ShieldConfig
from paco_jax.types import Schedule
from tests import test_parity as parity

CONFIG = ShieldConfig()
CONFIGS = dict(parity.CONFIGS, no_tank_accounting=CONFIG.replace(enable_tank=False, enable_tank_accounting=False))
N = 20_000
SEED = 4242

# ----------------------------------------------------------------------------------------------- draws

def _pick(rng, n, options, weights):
    return parity._pick(rng, n, options, weights)


def _dt(rng, n, config=CONFIG):
    nominal = config.dt_s
    return _pick(rng, n, [np.full(n, nominal), nominal * rng.uniform(0.9, 1.1, n), rng.uniform(1e-4, 0.3, n),
                          parity._log_uniform(rng, 1e-7, 1e-4, n)], [0.4, 0.3, 0.2, 0.1])


def hard_candidate(rng, n, theta_prev: Schedule, dt, config=CONFIG) -> Schedule:
    """Mass jumps around what the damping backs (0.5-3x), damping near and beyond its box, stiffness jumps."""
    damping = _pick(rng, n, [parity._log_uniform(rng, 5, 500, (n, 6)), rng.uniform(450, 500, (n, 6)),
                             rng.uniform(0, 5, (n, 6)), rng.uniform(500, 800, (n, 6))], [0.6, 0.2, 0.1, 0.1])
    backed = 2 * np.asarray(dt)[:, None] * (np.clip(damping, 5, 500) - config.d_margin)
    mass = theta_prev.mass + backed * rng.uniform(0.5, 3.0, (n, 6))
    mass = np.where(rng.random((n, 6)) < 0.1, theta_prev.mass * rng.uniform(0.1, 1, (n, 6)), mass)
    mass = np.where(rng.random((n, 6)) < 0.05, rng.uniform(0, 20, (n, 6)), mass)
    stiffness = np.where(rng.random((n, 6)) < 0.5, theta_prev.stiffness + rng.uniform(0, 1500, (n, 6)),
                         rng.uniform(-100, 2500, (n, 6)))
    return Schedule(mass, damping, stiffness)


def _empty_tank(rng, n, config=CONFIG):
    return _pick(rng, n, [rng.uniform(config.tank_min, config.tank_min + 0.5, n), np.full(n, config.tank_min),
                          rng.uniform(config.tank_min, config.tank_max, n), np.full(n, config.tank_max)],
                 [0.5, 0.2, 0.2, 0.1])


def draw_project(rng, n, config=CONFIG):
    theta_prev = parity.draw_box_schedule(rng, n, config)
    dt = _dt(rng, n, config)
    return hard_candidate(rng, n, theta_prev, dt, config), theta_prev, dt


def draw_margin(rng, n, config=CONFIG):
    theta0, theta_prev, dt = draw_project(rng, n, config)
    return (np.clip(theta0.mass, config.mass_min, config.mass_max),
            np.clip(theta0.damping, config.damping_min, config.damping_max), theta_prev.mass, dt)


def _envelopes(rng, n, config=CONFIG):
    position, velocity = parity.draw_position_velocity(rng, n, config, nonfinite=0)
    return (np.abs(position) + np.asarray(config.position_pad), np.abs(velocity) + np.asarray(config.velocity_pad))


def draw_tank(rng, n, config=CONFIG):
    theta_prev = parity.draw_box_schedule(rng, n, config)
    theta_pass = Schedule(np.clip(theta_prev.mass + rng.uniform(-1, 5, (n, 6)), config.mass_min, config.mass_max),
                          parity.draw_box_schedule(rng, n, config).damping,
                          np.clip(theta_prev.stiffness + rng.uniform(-300, 1500, (n, 6)), config.stiffness_min,
                                  config.stiffness_max))
    credit = _pick(rng, n, [np.zeros(n), rng.uniform(0, 0.05, n), rng.uniform(0, 5, n)], [0.3, 0.4, 0.3])
    return (theta_pass, theta_prev, _empty_tank(rng, n, config), credit) + _envelopes(rng, n, config)


def draw_active_storage(rng, n, config=CONFIG):
    theta_pass, theta_prev, _, _, x_bar, v_bar = draw_tank(rng, n, config)
    return theta_pass, theta_prev, x_bar, v_bar


def draw_recovery(rng, n, config=CONFIG):
    theta_prev = parity.draw_box_schedule(rng, n, config)
    return hard_candidate(rng, n, theta_prev, _dt(rng, n, config), config), rng.random(n) < 0.5


def draw_governor(rng, n, config=CONFIG):
    """Forces around every threshold, stamps around the staleness limit, holds near their timeout."""
    args = list(parity.draw_governor_args(rng, n, config))
    governor = args[0]._replace(hold_elapsed_s=_pick(rng, n, [np.zeros(n), rng.uniform(0.25, 0.35, n)],
                                                     [0.5, 0.5]),
                                lateral_impulse=rng.uniform(5, 7, n), torque_impulse=rng.uniform(1, 1.4, n))
    args[0] = governor
    return tuple(args)


def draw_shield_step(rng, n, config=CONFIG):
    """Half the rows as test_parity draws them (every fault and event), half clean: a valid, fresh,
    in-context proposal and measurements under the soft thresholds, so the projection and the tank run on
    the hard candidates; the tank nearly empty in half the rows, the candidates margin-short."""
    time_s = rng.uniform(1, 100, n)
    state = parity.draw_state(rng, n, time_s, config)
    inputs = parity.draw_inputs(rng, n, state, time_s, config)
    clean = rng.random(n) < 0.5
    dt = np.where(rng.random(n) < 0.06, inputs.dt_s, _dt(rng, n, config))  # mostly valid: projections run
    fresh = hard_candidate(rng, n, state.theta, np.where(np.isfinite(dt) & (dt > 0), dt, config.dt_s), config)
    if config.enable_gate:
        fresh = Schedule(*(np.where(clean[:, None], v, parity._with_nonfinite(rng, v, 0.03)) for v in fresh))
    latched = hard_candidate(rng, n, state.theta, np.full(n, config.dt_s), config)
    governor = draw_governor(rng, n, config)[0]
    calm = parity.draw_wrench(rng, n, nonfinite=0) * np.array([0.5, 0.5, 1, 0.3, 0.3, 0.3])
    governor = governor._replace(mode=np.where(clean & (rng.random(n) < 0.85), 0, governor.mode).astype(np.int32),
                                 hold_elapsed_s=np.where(clean, 0.0, governor.hold_elapsed_s),
                                 lateral_impulse=np.where(clean, rng.uniform(0, 6.5, n), governor.lateral_impulse),
                                 torque_impulse=np.where(clean, rng.uniform(0, 1.1, n), governor.torque_impulse),
                                 last_force=np.where(clean[:, None], calm[:, :3] + rng.normal(0, 5, (n, 3)),
                                                     governor.last_force))
    state = state._replace(tank_energy=_empty_tank(rng, n, config), terminated=~clean & (rng.random(n) < 0.04),
                           governor=governor, cache=state.cache._replace(theta=latched),
                           binding=np.where(clean, 0, state.binding).astype(np.int32))
    p = inputs.proposal
    issued = np.where(clean, time_s - rng.uniform(0, 0.25, n), p.issued_s)
    with np.errstate(invalid="ignore"):
        received = np.where(clean, issued + rng.uniform(0, 0.1, n) * (time_s - issued), p.received_s)
    proposal = p._replace(theta=fresh, present=p.present | clean,
                          binding=np.where(clean, 0, p.binding).astype(np.int32),
                          stage=np.where(clean, 0, p.stage).astype(np.int32), issued_s=issued,
                          received_s=received,
                          target_offset=np.where(clean[:, None], 0.0, p.target_offset),
                          context_id=np.where(clean, 0, p.context_id).astype(np.int32),
                          binding_valid=p.binding_valid | clean)
    position, velocity = parity.draw_position_velocity(rng, n, config, nonfinite=0)
    inside = lambda v, limit: np.clip(v, -0.9 * np.asarray(limit), 0.9 * np.asarray(limit))  # noqa: E731
    inputs = inputs._replace(
        proposal=proposal, dt_s=dt, time_s=np.where(~clean & (rng.random(n) < 0.02), np.nan, time_s),
        wrench=np.where(clean[:, None], calm, inputs.wrench),
        wrench_stamp_s=np.where(clean, time_s - rng.uniform(0, 0.04, n), inputs.wrench_stamp_s),
        position=np.where(clean[:, None], inside(position, config.position_limit), inputs.position),
        velocity=np.where(clean[:, None], inside(velocity, config.velocity_limit), inputs.velocity),
        state_stamp_s=np.where(clean, time_s - rng.uniform(0, 0.04, n), inputs.state_stamp_s),
        context_id=np.where(clean, 0, inputs.context_id).astype(np.int32),
        num_bindings=np.where(clean, 3, inputs.num_bindings).astype(np.int32))
    return state, inputs


def draw_admittance(rng, n, config=CONFIG):
    return parity.draw_admittance_args(rng, n, config)


def draw_residual(rng, n, config=CONFIG):
    return parity.draw_residual_args(rng, n, config)


class HardCase(NamedTuple):
    jax_fn: object
    numpy_fn: object
    draw: object
    configs: tuple  # config names; () for functions without a config


CASES = {
    "margin": HardCase(energy_jax.margin, energy_np.margin, draw_margin, ()),
    "project": HardCase(shield_jax.project, shield_np.project, draw_project, ("default", "no_box", "no_margin")),
    "active_storage": HardCase(energy_jax.active_storage, energy_np.active_storage, draw_active_storage, ()),
    "tank_update": HardCase(shield_jax.tank_update, shield_np.tank_update, draw_tank,
                            ("default", "no_tank", "no_tank_accounting")),
    "recovery": HardCase(shield_jax.recovery, shield_np.recovery, draw_recovery, ("default",)),
    "governor_step": HardCase(shield_jax.governor_step, shield_np.governor_step, draw_governor, ("default",)),
    "shield_step": HardCase(shield_jax.shield_step, shield_np.shield_step, draw_shield_step,
                            tuple(name for name in CONFIGS if name != "nothing")),
    "admittance_step": HardCase(admittance_jax.admittance_step, admittance_np.admittance_step, draw_admittance, ()),
    "fixed_parameter_residual": HardCase(energy_jax.fixed_parameter_residual, energy_np.fixed_parameter_residual,
                                         draw_residual, ()),
}


def case_ids():
    return [(name, config) for name, case in CASES.items() for config in (case.configs or (None,))]


# --------------------------------------------------------------------------------------------- metrics

class Stats(NamedTuple):
    """Errors |numpy - JAX| relative to, and in ulps of, a size: for a field that is a difference of large
    terms (energy balances, margins, an interpolated schedule entry: `parity.CANCELLATION_SCALE`, and the
    per-element margin terms of `element_scales`) max(|value|, the size of its terms), over every finite
    element; for any other field the value itself, over the elements at least its floor (1e-12 / 1e-6)
    away from zero."""

    worst_rel: float
    rel_field: str
    worst_ulps: float
    ulps_field: str
    values: int  # elements measured
    near_zero: int  # finite elements left out (below the floor; held to it by the assertion only)


def margin_terms(mass, damping, prev_mass, dt):
    """The size of the terms of rho = 2 D - (M - M_prev) / dt, per axis: an ulp of M over a tiny dt (1e-7 s)
    is an error of order M eps / dt in rho, far above test_parity's fixed floor of 1024."""
    with np.errstate(all="ignore"):
        return 2 * np.abs(damping) + (np.abs(mass) + np.abs(prev_mass)) / np.asarray(dt)[..., None]


def element_scales(name, args, expected):
    """Per-element term sizes where a field is a difference of terms whose size varies (the margin: 2 D and
    dM / dt; the port's x + dt v+ and M v + dt (F - K x)), for its floor and its error measures."""
    if name == "margin":
        return {"margin": margin_terms(*args)}
    if name == "admittance_step":
        theta, position, velocity, wrench, dt, _ = args
        moved = expected
        with np.errstate(all="ignore"):
            step = np.abs(np.asarray(dt)[..., None] * moved.velocity)
            numerator = (np.abs(theta.mass * velocity) + np.abs(dt)[..., None] * (
                np.abs(wrench) + np.abs(theta.stiffness * position)))
            velocity_terms = numerator / (theta.mass + np.abs(dt)[..., None] * theta.damping)
        return {"position": np.abs(position) + step, "velocity": velocity_terms}
    if name == "shield_step":
        prev, inputs = args
        trace = expected[1]
        dt = np.where(trace.dt_ok, inputs.dt_s, CONFIG.dt_s)
        return {"margin_min": np.nanmax(margin_terms(trace.theta.mass, trace.theta.damping, prev.theta.mass, dt),
                                        axis=-1)}
    return {}


def floor_from_terms(field, scales):
    return field in parity.CANCELLATION_SCALE or bool(scales and field in scales)


def compare(actual, expected, dtype, label, rtol=None, scales=None):
    """Assert the parity rules of the module docstring; return the Stats of the float fields. `scales` maps a
    field to per-element term sizes for its floor (8 eps of them), where a fixed size does not bound them."""
    default_rtol, atol = parity.TOLERANCE[np.dtype(dtype)]
    rtol = default_rtol if rtol is None else rtol
    eps = np.finfo(dtype).eps
    stats = dict(worst_rel=0.0, rel_field="", worst_ulps=0.0, ulps_field="", values=0, near_zero=0)
    actual_leaves = jax.tree_util.tree_flatten_with_path(actual)[0]
    expected_leaves = jax.tree_util.tree_flatten_with_path(expected)[0]
    assert [p for p, _ in actual_leaves] == [p for p, _ in expected_leaves], label
    for (path, a), (_, e) in zip(actual_leaves, expected_leaves):
        where = f"{label}{jax.tree_util.keystr(path)}"
        a, e = np.asarray(a), np.asarray(e)
        assert a.dtype == e.dtype, f"{where}: dtype {a.dtype}, JAX gives {e.dtype}"
        a = np.broadcast_to(a, e.shape)
        if e.dtype.kind != "f":
            np.testing.assert_array_equal(a, e, err_msg=f"{where}: a discrete decision differs")
            continue
        field = getattr(path[-1], "name", "") if path else label.split("[")[0]
        floor = max(atol, 8 * eps * parity.CANCELLATION_SCALE.get(field, 0.0))
        if scales and field in scales:
            floor = np.maximum(floor, 8 * eps * np.nan_to_num(scales[field], nan=0.0, posinf=0.0))
        np.testing.assert_array_equal(np.isfinite(a), np.isfinite(e), err_msg=f"{where}: finiteness differs")
        with np.errstate(invalid="ignore"):
            bad = ~((np.abs(a - e) <= floor + rtol * np.abs(e)) | (a == e) | (np.isnan(a) & np.isnan(e)))
        if bad.any():
            i = np.unravel_index(np.argmax(bad), bad.shape)
            floor_i = np.broadcast_to(floor, e.shape)[i]
            raise AssertionError(f"{where}: {int(bad.sum())} of {bad.size} beyond rtol {rtol} + floor; first at {i}: "
                                 f"numpy {a[i]!r}, JAX {e[i]!r}, floor {floor_i:.3g}")
        # Measured against the size of the terms where the field is a difference of large ones (its floor is
        # 8 eps of that size), else against the value itself where it is at least its floor.
        finite = np.isfinite(e)
        term_size = np.broadcast_to(floor / (8 * eps), e.shape) if floor_from_terms(field, scales) else None
        if term_size is None:
            conditioned = finite & (np.abs(np.where(finite, e, 0)) >= floor)
            size = np.abs(np.where(conditioned, e, 1))
        else:
            conditioned = finite
            size = np.maximum(np.abs(np.where(finite, e, 0)), term_size)
        stats["values"] += int(conditioned.sum())
        stats["near_zero"] += int((finite & ~conditioned).sum())
        if not conditioned.any():
            continue
        with np.errstate(invalid="ignore"):
            error = np.abs(a.astype(float) - e.astype(float))[conditioned]
        rel = float((error / size[conditioned]).max())
        ulps = float((error / np.spacing(size[conditioned].astype(e.dtype)).astype(float)).max())
        name = jax.tree_util.keystr(path) or label
        if rel > stats["worst_rel"]:
            stats["worst_rel"], stats["rel_field"] = rel, name
        if ulps > stats["worst_ulps"]:
            stats["worst_ulps"], stats["ulps_field"] = ulps, name
    return Stats(**stats)


@functools.lru_cache(maxsize=None)
def _jax_batched(name, config_name):
    case = CASES[name]
    fn = functools.partial(case.jax_fn, CONFIGS[config_name]) if config_name else case.jax_fn
    return jax.jit(jax.vmap(fn))


def run_case(name, config_name, dtype, n=N):
    """(numpy result, JAX result, args) of one case on `n` hard draws."""
    case = CASES[name]
    config = CONFIGS[config_name or "default"]
    rng = np.random.default_rng([SEED, list(CASES).index(name), (case.configs or (None,)).index(config_name),
                                 np.dtype(dtype).itemsize])
    args = parity.cast(case.draw(rng, n, config), dtype)
    expected = jax.tree.map(np.asarray, _jax_batched(name, config_name)(*jax.tree.map(jnp.asarray, args)))
    numpy_fn = functools.partial(case.numpy_fn, config) if config_name else case.numpy_fn
    with np.errstate(all="ignore"):
        actual = numpy_fn(*args)
    return actual, expected, args


@pytest.fixture(params=[np.float32, np.float64], ids=["float32", "float64"])
def dtype(request):
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", request.param == np.float64)
    yield np.dtype(request.param)
    jax.config.update("jax_enable_x64", previous)


RESULTS: dict = {}  # (name, config, dtype) -> Stats, for the summary table


# ----------------------------------------------------------------------------------------------- tests

@pytest.mark.parametrize("name,config_name", case_ids(), ids=lambda v: str(v))
def test_numpy_port_matches_jax_on_the_hard_paths(name, config_name, dtype):
    actual, expected, args = run_case(name, config_name, dtype)
    RESULTS[(name, config_name, dtype.name)] = compare(actual, expected, dtype, f"{name}[{config_name}]",
                                                       scales=element_scales(name, args, expected))


def test_hard_draws_reach_the_hard_paths():
    """On the JAX side (float64): margin-short raises and cuts, beta < 1 and = 0, every governor mode,
    latched and recovery candidates, stale proposals and stale wrench samples, projections on valid dt."""
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    try:
        _, projected, (theta0, theta_prev, dt) = run_case("project", "default", np.float64)
        clipped = energy_np.clip_to_box(CONFIG, theta0)
        short = energy_np.margin(clipped.mass, clipped.damping, theta_prev.mass, dt) < 2 * CONFIG.d_margin
        raised = short & (projected.damping > clipped.damping)
        cut = short & (projected.mass < clipped.mass) & (projected.mass > theta_prev.mass)
        assert short.mean() > 0.3 and raised.sum() > 1000 and cut.sum() > 1000, (short.mean(), raised.sum(), cut.sum())
        _, tank, _ = run_case("tank_update", "default", np.float64)
        assert ((tank.beta > 0) & (tank.beta < 1)).mean() > 0.2 and (tank.beta == 0).sum() > 100
        _, (state, trace), (prev, inputs) = run_case("shield_step", "default", np.float64)
        assert set(np.unique(trace.governor_mode)) == {int(m) for m in GovernorMode}
        assert set(np.unique(trace.candidate)) == {0, 1, 2, 3}
        assert ((trace.beta > 0) & (trace.beta < 1)).sum() > 1000 and trace.dt_ok.mean() > 0.85
        assert ((trace.gate_reasons & 4) != 0).sum() > 1000  # stale proposals
        assert ((trace.governor_events & 128) != 0).sum() > 1000  # stale wrench samples
        used = trace.accepted & (trace.candidate == 0) & trace.dt_ok
        assert (used & np.any(trace.theta.damping > np.clip(inputs.proposal.theta.damping, 5, 500), axis=1)).sum() > 500
    finally:
        jax.config.update("jax_enable_x64", previous)


def _hard_sequence(rng, steps, config=CONFIG):
    """An open-loop 250 Hz sequence of margin-short, tank-limited proposals at the control rate: mass steps
    0.5 <-> 5 kg, stiffness steps 50 <-> 2000 N/m, damping 5-40 N s/m, a moving port, some forces."""
    sequence = parity.draw_sequence(rng, steps, config, "forces")
    k = np.arange(steps)
    mass = np.where(((k // 5) % 2 == 1)[:, None], 5.0, 0.5) * rng.uniform(0.9, 1.1, (steps, 6))
    stiffness = np.where((((k + 2) // 5) % 2 == 1)[:, None], 2000.0, 50.0) * rng.uniform(0.5, 1.0, (steps, 6))
    theta = Schedule(mass, rng.uniform(5, 40, (steps, 6)), stiffness)
    proposal = sequence.proposal._replace(present=np.ones(steps, bool), theta=theta,
                                          issued_s=sequence.time_s - 0.01, received_s=sequence.time_s - 0.005)
    position = 0.03 * np.sin(np.outer(k, rng.uniform(0.02, 0.2, 6)))
    velocity = 0.3 * np.cos(np.outer(k, rng.uniform(0.02, 0.2, 6)))
    return sequence._replace(proposal=proposal, position=position, velocity=velocity)


@pytest.mark.parametrize("config_name", ["default", "no_tank_accounting"])
def test_scanned_hard_sequences_match_a_numpy_loop(config_name, dtype):
    """lax.scan(shield_step) vs the numpy loop over margin-short, tank-limited sequences, every sample."""
    config = CONFIGS[config_name]
    steps = 300
    sequences = [parity.cast(_hard_sequence(np.random.default_rng([SEED, 9, i]), steps), dtype) for i in range(4)]
    batched = jax.tree.map(lambda *leaves: jnp.stack(leaves), *sequences)
    init = shield_jax.shield_init(config, dtype)
    scanned = jax.tree.map(np.asarray, jax.jit(jax.vmap(functools.partial(parity.run_sequence_jax, config),
                                                        in_axes=(None, 0)))(init, batched))
    for i, sequence in enumerate(sequences):
        looped = parity.run_sequence_numpy(config, shield_np.shield_init(config, dtype), sequence)
        expected = jax.tree.map(lambda x: x[i], scanned)
        RESULTS[(f"shield_step sequence {i}", config_name, dtype.name)] = compare(
            looped, expected, dtype, f"sequence {i}[{config_name}]", rtol=parity.SEQUENCE_RTOL[np.dtype(dtype)],
            scales=element_scales("shield_step", (jax.tree.map(lambda x: x[i], _previous_states(init, scanned)),
                                                  sequence), expected))
        trace = expected[1]
        if config_name == "default":
            assert (trace.beta < 1).sum() > 20 and (trace.theta.damping > 40).any()


def _previous_states(init, scanned):
    """The state before each sample of scanned (states, traces) with a leading sequence axis."""
    states = scanned[0]
    first = jax.tree.map(lambda x, s: np.broadcast_to(np.asarray(x), s[:, :1].shape), init, states)
    return jax.tree.map(lambda f, s: np.concatenate([f, s[:, :-1]], axis=1), first, states)


def test_tank_accounting_switch_needs_the_tank_off_and_keeps_e_constant():
    with pytest.raises(ValueError, match="ShieldConfig.enable_tank_accounting must be True while enable_tank"):
        ShieldConfig(enable_tank_accounting=False)
    with pytest.raises(ValueError, match="ShieldConfig.enable_tank_accounting must be a bool"):
        ShieldConfig(enable_tank=False, enable_tank_accounting=1)
    config = CONFIGS["no_tank_accounting"]
    rng = np.random.default_rng(1)
    args = draw_tank(rng, 256, config)
    jax_tank = jax.vmap(functools.partial(shield_jax.tank_update, config))
    for result in (shield_np.tank_update(config, *args), jax_tank(*jax.tree.map(jnp.asarray, args))):
        np.testing.assert_array_equal(result.tank_energy, np.asarray(args[2], result.tank_energy.dtype))
        np.testing.assert_array_equal(result.beta, 1.0)
        np.testing.assert_array_equal(result.theta.stiffness, np.asarray(args[0].stiffness, result.tank_energy.dtype))
    booked = shield_np.tank_update(CONFIGS["no_tank"], *args)
    assert (booked.tank_energy < config.tank_min).any()  # the other ablation books (and overdraws) E


def summary_table(results) -> str:
    """Markdown: worst relative error and ulp distance per function, configuration and dtype."""
    lines = ["| function | config | dtype | values (near zero) | worst rel. error | in | worst ulps | in |",
             "|---|---|---|---|---|---|---|---|"]
    for (name, config, dtype), s in sorted(results.items(), key=lambda item: (item[0][0], str(item[0][1]),
                                                                             item[0][2])):
        lines.append(f"| {name} | {config or '-'} | {dtype} | {s.values} ({s.near_zero}) | {s.worst_rel:.2e} | "
                     f"{s.rel_field or '-'} | {s.worst_ulps:.0f} | {s.ulps_field or '-'} |")
    return "\n".join(lines)


def test_print_the_hard_path_parity_table(capsys):
    """Runs last in this module: prints what the tests above measured (visible with -s)."""
    if RESULTS:
        with capsys.disabled():
            print("\n" + summary_table(RESULTS))


if __name__ == "__main__":  # python tests/test_parity_hard_paths.py: the table for every case
    for x64 in (False, True):
        jax.config.update("jax_enable_x64", x64)
        dtype = np.dtype(np.float64 if x64 else np.float32)
        for name, config_name in case_ids():
            actual, expected, args = run_case(name, config_name, dtype)
            RESULTS[(name, config_name, dtype.name)] = compare(actual, expected, dtype, f"{name}[{config_name}]",
                                                               scales=element_scales(name, args, expected))
    print(summary_table(RESULTS))
    sys.exit(0)
