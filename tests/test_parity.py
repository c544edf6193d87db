"""Parity of the numpy port (`hardware/`) with `paco_jax`, field by field.

As MuJoCo MJX's tests hold `mjx.step` to C MuJoCo: the same inputs go to `jax.jit(jax.vmap(f))` and to
the numpy twin of `f` (broadcast over the batch axis), and every output leaf is compared, by path, at a
stated tolerance: float64 to 1e-9 relative, float32 to 1e-5 relative, each with a small absolute floor for
values near zero (`TOLERANCE`); integer and bool fields, and every dtype, exactly. Each function gets
`NUM_VECTORS` random vectors per dtype from a `draw_*` below; the draws mix in-box and out-of-box
schedules, margin-short mass jumps, empty and full tanks, every governor mode and event, every gate
reason, missing proposals, stale, future and non-finite stamps, invalid dt and non-finite entries, and
`test_draws_cover_every_branch` proves they do. A scan test runs `lax.scan(shield_step)` against a Python
loop of the numpy `shield_step` over whole sequences.

Rounding and thresholds. XLA on CPU fuses a + b * c into an FMA, divides by a broadcast scalar as a
multiply by its reciprocal, sums in another order, has its own `exp` and flushes subnormals, so the two
sides differ in the last bits (hence the floors for differences of large terms, `CANCELLATION_SCALE`). A
discrete decision can only differ where a value lands within rounding of its threshold. The draws keep
off those boundaries (no subnormals, thresholds not hit on purpose), except where the shield lands on one
by construction: `project` cuts a mass jump to the margin's edge and checks it again, and `shield_step`
re-rounds every raised or cut schedule in the tank before checking it again. On those axes the draws
are snapped to a dyadic grid on which that arithmetic is exact on both sides (`_snap_margin_cases` says
why; `test_margin_snapping_changes_only_boundary_axes` bounds how many rows that touches: about 38 % of
the `project` rows and 67 % of the `shield_step` rows, each on its boundary axes only).

With the gate off, a non-finite proposal reaches min/max reductions, where XLA on CPU drops NaN in large
batches (openxla/xla#21461); those draws stay finite and a separate test checks them sample by sample.

x64 is switched on per test by the `dtype` fixture (`jax.enable_x64` as a context manager), and back off
after it, so no global state leaks into other tests.

The draws and the case table are shared with `tests/golden/make_golden.py` and `tests/test_golden.py`.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hardware import admittance_np, energy_np, shield_np
from paco_jax import admittance as admittance_jax
from paco_jax import energy as energy_jax
from paco_jax import shield as shield_jax
from paco_jax.config import CandidateKind, GateReason, GovernorEvent, GovernorMode, ShieldConfig
from paco_jax.types import GovernorState, Proposal, ProposalCache, Schedule, ShieldInput, ShieldState

NUM_VECTORS = 10_000
SEED = 2026
# dtype -> (rtol, atol): atol is a small floor for values near zero.
TOLERANCE = {np.dtype(np.float64): (1e-9, 1e-12), np.dtype(np.float32): (1e-5, 1e-6)}
# Fields that are differences of much larger terms, with the size of those terms: energy balances (the
# residual of Eq. 6, the storage slack of Eq. 7, an unclamped tank) are storages and tank energies up to
# ~256 J; margins are 2 D - dM/dt with 2 D up to 1000; the tank scales a schedule change, so a schedule
# entry can be a small difference of box-sized terms (M <= 10, D <= 500, K <= 2000). Their floor is 8 ulps
# of that size (2.4e-4 J, 1e-3 and 2e-3 N/m in float32; 1e-12 or less in float64): one ulp of a term may
# remain after the cancellation.
CANCELLATION_SCALE = {"residual": 256.0, "fixed_parameter_residual": 256.0, "storage_slack": 256.0,
                      "tank_energy": 256.0, "margin_min": 1024.0, "margin": 1024.0,
                      # the tank's interpolation theta_prev + beta (theta_pass - theta_prev) near zero
                      "mass": 16.0, "damping": 512.0, "stiffness": 2048.0}

# Sequences compound rounding over hundreds of samples, most through the tank: beta = (E^- - E_min) / (alpha
# A) is ill-conditioned near an empty tank and scales a whole schedule change. Over 48 float32 sequences of
# 300 samples the largest relative error was 1.9e-5 (no discrete decision differed); float64 stays at 1e-9.
SEQUENCE_RTOL = {np.dtype(np.float64): 1e-9, np.dtype(np.float32): 5e-5}

CONFIG = ShieldConfig()
CONFIGS = {
    "default": CONFIG,
    "no_gate": CONFIG.replace(enable_gate=False),
    "no_box": CONFIG.replace(enable_box=False),
    "no_margin": CONFIG.replace(enable_margin=False),
    "no_tank": CONFIG.replace(enable_tank=False),
    "nothing": CONFIG.replace(enable_gate=False, enable_box=False, enable_margin=False, enable_tank=False),
}


# ----------------------------------------------------------------------------------------------- draws

def _pick(rng, n, options, weights):
    """Per sample, one of `options` (arrays of the same shape, leading axis n) with the given weights."""
    weights = np.asarray(weights, float)
    index = rng.choice(len(options), size=n, p=weights / weights.sum())
    options = np.stack([np.broadcast_to(np.asarray(o), np.shape(options[0])) for o in options])
    return np.take_along_axis(options, index.reshape((1, n) + (1,) * (options.ndim - 2)), axis=0)[0]


def _log_uniform(rng, low, high, shape):
    return np.exp(rng.uniform(np.log(low), np.log(high), shape))


def _with_nonfinite(rng, values, fraction):
    """Put NaN, +inf or -inf into about `fraction` of the rows, at random entries."""
    values = np.array(values, float)
    rows = rng.random(values.shape[0]) < fraction
    entries = rows.reshape((-1,) + (1,) * (values.ndim - 1)) & (rng.random(values.shape) < 0.4)
    values[entries] = rng.choice([np.nan, np.inf, -np.inf], size=int(entries.sum()))
    return values


def _box(config, name):
    return np.asarray(getattr(config, name), float)


def draw_box_schedule(rng, n, config=CONFIG) -> Schedule:
    """A schedule inside Theta_box: log-uniform mass and damping, stiffness with exact zeros and edges."""
    mass = _log_uniform(rng, _box(config, "mass_min"), _box(config, "mass_max"), (n, 6))
    damping = _log_uniform(rng, _box(config, "damping_min"), _box(config, "damping_max"), (n, 6))
    stiffness = rng.uniform(0, _box(config, "stiffness_max"), (n, 6))
    stiffness = _pick(rng, n, [stiffness, np.zeros((n, 6)), np.full((n, 6), _box(config, "stiffness_max"))],
                      [0.85, 0.10, 0.05])
    mass = _pick(rng, n, [mass, np.full((n, 6), _box(config, "mass_min"))], [0.95, 0.05])
    damping = _pick(rng, n, [damping, np.full((n, 6), _box(config, "damping_max"))], [0.95, 0.05])
    return Schedule(mass, damping, stiffness)


def draw_candidate(rng, n, theta_prev: Schedule, config=CONFIG, nonfinite=0.05) -> Schedule:
    """A candidate theta^0 around theta_prev: in-box, small and large jumps, out-of-box, huge, decreasing."""
    fresh = draw_box_schedule(rng, n, config)
    near = Schedule(*(p * (1 + rng.uniform(-0.05, 0.05, (n, 6))) for p in theta_prev))
    jump = Schedule(theta_prev.mass + rng.uniform(0, 6, (n, 6)),
                    theta_prev.damping * rng.uniform(0.5, 1.5, (n, 6)),
                    theta_prev.stiffness + rng.uniform(-500, 500, (n, 6)))
    low = Schedule(*(np.minimum(f, p) for f, p in zip(fresh, theta_prev)))  # only decreases: zero charge
    outside = Schedule(rng.uniform(-5, 30, (n, 6)), rng.uniform(-100, 1500, (n, 6)),
                       rng.uniform(-1000, 5000, (n, 6)))
    huge = Schedule(*(rng.choice([-1, 1], (n, 6)) * _log_uniform(rng, 1e3, 1e20, (n, 6)) for _ in range(3)))
    options = [fresh, near, jump, low, theta_prev, outside, huge]
    weights = [0.25, 0.15, 0.2, 0.1, 0.05, 0.15, 0.1]
    index = rng.choice(len(options), size=n, p=np.asarray(weights) / sum(weights))
    out = []
    for field in range(3):
        stacked = np.stack([np.asarray(o[field]) for o in options])
        out.append(_with_nonfinite(rng, stacked[index, np.arange(n)], nonfinite))
    return Schedule(*out)


def draw_dt(rng, n, config=CONFIG, invalid=0.0):
    """dt: mostly nominal, some jittered or long, a few tiny; with `invalid`, 0, < 0, NaN, inf and too long."""
    valid = _pick(rng, n, [np.full(n, config.dt_s), rng.uniform(1e-4, config.stale_command_s, n),
                           _log_uniform(rng, 1e-7, 1e-4, n), np.full(n, config.stale_command_s)],
                  [0.6, 0.3, 0.05, 0.05])
    if not invalid:
        return valid
    bad = _pick(rng, n, [np.zeros(n), -rng.uniform(1e-4, 1, n), np.full(n, np.nan), np.full(n, np.inf),
                         np.full(n, -np.inf), rng.uniform(config.stale_command_s * 1.01, 2, n)],
                [1, 1, 1, 1, 0.5, 1])
    return np.where(rng.random(n) < invalid, bad, valid)


def draw_age(rng, n, limit, fresh=0.75):
    """Ages around a staleness limit: fresh, stale, future-dated, NaN and infinite."""
    return _pick(rng, n, [rng.uniform(0, limit * 0.98, n), rng.uniform(limit * 1.02, 10 * limit, n),
                          -rng.uniform(1e-3, 0.2, n), np.full(n, np.nan), np.full(n, np.inf),
                          np.full(n, -np.inf)],
                 [fresh, 0.12, 0.04, 0.03, 0.03, 0.03])


def draw_wrench(rng, n, nonfinite=0.05):
    """Lateral force 0-40 N, torque 0-3 N m (soft and hard limits 15/25 N, 1/2 N m), Fz to +-40 N."""
    angle = rng.uniform(0, 2 * np.pi, n)
    lateral = _pick(rng, n, [rng.uniform(0, 14.5, n), rng.uniform(15.5, 24.5, n), rng.uniform(25.5, 40, n)],
                    [0.6, 0.25, 0.15])
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    torque = _pick(rng, n, [rng.uniform(0, 0.95, n), rng.uniform(1.05, 1.95, n), rng.uniform(2.05, 3, n)],
                   [0.6, 0.25, 0.15])
    wrench = np.concatenate([(lateral * np.cos(angle))[:, None], (lateral * np.sin(angle))[:, None],
                             rng.uniform(-40, 40, (n, 1)), direction * torque[:, None]], axis=-1)
    return _with_nonfinite(rng, wrench, nonfinite)


def draw_governor(rng, n) -> GovernorState:
    return GovernorState(
        mode=rng.integers(0, len(GovernorMode), n).astype(np.int32),
        latch_remaining_s=_pick(rng, n, [np.zeros(n), rng.uniform(0, 0.25, n)], [0.3, 0.7]),
        hold_elapsed_s=_pick(rng, n, [np.zeros(n), rng.uniform(0, 0.35, n)], [0.5, 0.5]),
        lateral_impulse=rng.uniform(0, 8, n), torque_impulse=rng.uniform(0, 1.6, n),
        last_force=rng.uniform(-30, 30, (n, 3)), has_last_force=rng.random(n) < 0.8)


def draw_position_velocity(rng, n, config=CONFIG, nonfinite=0.04):
    """x and v inside their limits, a few beyond them, a few non-finite."""
    position_limit, velocity_limit = _box(config, "position_limit"), _box(config, "velocity_limit")
    position = rng.uniform(-0.95, 0.95, (n, 6)) * position_limit
    velocity = rng.uniform(-0.95, 0.95, (n, 6)) * velocity_limit
    out = rng.random(n) < 0.05
    position[out, rng.integers(0, 6, out.sum())] *= 1.5
    out = rng.random(n) < 0.05
    velocity[out, rng.integers(0, 6, out.sum())] *= 1.5
    return _with_nonfinite(rng, position, nonfinite), _with_nonfinite(rng, velocity, nonfinite)


def draw_state(rng, n, time_s, config=CONFIG) -> ShieldState:
    theta = draw_box_schedule(rng, n, config)
    cache_age = _pick(rng, n, [rng.uniform(0, 0.29, n), rng.uniform(0.31, 2, n), np.full(n, np.inf)],
                      [0.6, 0.3, 0.1])
    cache = ProposalCache(valid=rng.random(n) < 0.7, theta=draw_candidate(rng, n, theta, config, nonfinite=0),
                          binding=rng.integers(0, 3, n).astype(np.int32),
                          target_offset=rng.uniform(-0.005, 0.005, (n, 3)),
                          stage=rng.integers(0, config.num_stages, n).astype(np.int32),
                          recovery_cue=rng.random(n) < 0.2, issued_s=time_s - cache_age,
                          context_id=rng.integers(0, 2, n).astype(np.int32),
                          source_id=rng.integers(0, 6, n).astype(np.int32))
    tank = _pick(rng, n, [rng.uniform(config.tank_min, config.tank_max, n), np.full(n, config.tank_min),
                          np.full(n, config.tank_max)], [0.7, 0.15, 0.15])
    position, velocity = draw_position_velocity(rng, n, config, nonfinite=0)
    return ShieldState(theta=theta, tank_energy=tank, stage=rng.integers(0, config.num_stages, n).astype(np.int32),
                       binding=rng.integers(-1, 3, n).astype(np.int32), target_offset=rng.uniform(-0.005, 0.005, (n, 3)),
                       cache=cache,
                       governor=draw_governor(rng, n), prev_position=position, prev_velocity=velocity,
                       prev_wrench=draw_wrench(rng, n, 0),
                       has_prev=rng.random(n) < 0.8, terminated=rng.random(n) < 0.1)


def draw_proposal(rng, n, time_s, theta_prev, config=CONFIG, nonfinite=0.05) -> Proposal:
    age = draw_age(rng, n, config.stale_proposal_s)
    issued = time_s - age
    latency = _pick(rng, n, [rng.uniform(0, config.service_timeout_s * 0.98, n),
                             rng.uniform(config.service_timeout_s * 1.02, 1, n), -rng.uniform(1e-3, 0.1, n),
                             np.full(n, np.nan)], [0.85, 0.07, 0.05, 0.03])
    offsets = _pick(rng, n, [np.zeros((n, 3)), rng.uniform(-0.006, 0.006, (n, 3)),
                             rng.uniform(-0.03, 0.03, (n, 3)), np.full((n, 3), np.nan)], [0.5, 0.35, 0.1, 0.05])
    return Proposal(present=rng.random(n) < 0.8, binding=rng.integers(-1, 4, n).astype(np.int32),
                    target_offset=offsets,
                    stage=rng.integers(-1, config.num_stages + 1, n).astype(np.int32),
                    recovery_cue=rng.random(n) < 0.15, theta=draw_candidate(rng, n, theta_prev, config, nonfinite),
                    issued_s=issued, received_s=issued + latency,
                    context_id=np.where(rng.random(n) < 0.85, 0, rng.integers(1, 3, n)).astype(np.int32),
                    binding_valid=rng.random(n) < 0.9, source_id=rng.integers(0, 8, n).astype(np.int32))


def draw_inputs(rng, n, state: ShieldState, time_s, config=CONFIG) -> ShieldInput:
    position, velocity = draw_position_velocity(rng, n, config)
    time_now = np.where(rng.random(n) < 0.02, rng.choice([np.nan, np.inf], n), time_s)
    # With the gate off a non-finite schedule is accepted and reaches min/max reductions (the tank's
    # active storage, the trace's margin minimum), where XLA on CPU drops NaN in batches of ~1000 and more
    # (openxla/xla#21461) though JAX unbatched, numpy and IEEE propagate it. Those draws stay finite here;
    # `test_nonfinite_schedules_with_the_gate_off_match_unbatched_jax` covers them sample by sample.
    nonfinite = 0.05 if config.enable_gate else 0.0
    return ShieldInput(proposal=draw_proposal(rng, n, time_s, state.theta, config, nonfinite),
                       wrench=draw_wrench(rng, n), wrench_stamp_s=time_s - draw_age(rng, n, config.stale_wrench_s),
                       position=position, velocity=velocity,
                       state_stamp_s=time_s - draw_age(rng, n, config.stale_state_s, fresh=0.85),
                       time_s=time_now, dt_s=draw_dt(rng, n, config, invalid=0.12),
                       context_id=np.where(rng.random(n) < 0.9, 0, 1).astype(np.int32),
                       num_bindings=rng.integers(1, 4, n).astype(np.int32))


def _snap_margin_cases(candidates, theta_prev: Schedule, dt, config=CONFIG, allowed=None, after_tank=False):
    """Keep the projection off its rounding-decided boundaries; returns (candidates, theta_prev, dt, rows).

    Where a margin-short mass jump needs more damping than the box allows, Alg. 2 cuts the jump to
    M_prev + 2 dt (D_max - d_margin), one ulp down, and then checks the margin of the cut mass against
    2 d_margin again. The cut lands on that boundary by construction, so the check is decided by the last
    bits, and XLA's FMA in `M_prev + 2 dt (D - d_margin)` (one rounding, numpy has two) can flip it: the
    whole jump is then dropped on one side and kept on the other. The raise is one ulp above its boundary
    and `project` decides it alike on both sides; but `shield_step` (`after_tank=True`) re-rounds the
    raised schedule in the tank's theta_prev + beta (theta_pass - theta_prev), even at beta = 1, and checks
    the margin again, so there every short axis lands on the boundary. On the axes (in rows where
    `allowed`) on which a candidate takes the cut (comes within 1e-4 of it), or with `after_tank` is short
    at all, masses and damping, and the row's dt, are snapped to a dyadic grid (dt = 2^-4 .. 2^-8, M in
    steps of 2^-6, D of 2^-2, the previous mass >= 2^-3) on which every operation of the projection and of
    the tank's interpolation at beta = 1 is exact in float32 and float64, so both sides decide alike; the
    other axes keep their drawn values. `rows` counts the rows touched.
    """
    candidates = [Schedule(*map(np.array, c)) for c in candidates]
    theta_prev = Schedule(*map(np.array, theta_prev))
    dt = np.array(dt, float)
    axes = np.zeros(dt.shape + (6,), bool)
    damping_max = _box(config, "damping_max")
    with np.errstate(all="ignore"):
        for c in candidates:
            mass, damping = c.mass, c.damping
            if config.enable_box:
                mass = np.clip(mass, _box(config, "mass_min"), _box(config, "mass_max"))
                damping = np.clip(damping, _box(config, "damping_min"), damping_max)
            jump = mass - theta_prev.mass
            # Short, or within 1e-3 of 2 D of it: a float32 cast must not make an axis short unseen.
            short = 2 * damping - jump / dt[:, None] < 2 * config.d_margin + 1e-3 * np.abs(2 * damping)
            cut = config.d_margin + jump / (2 * dt[:, None]) >= damping_max * (1 - 1e-4)
            axes |= short if after_tank else short & cut
    if allowed is not None:
        axes &= allowed[:, None]
    rows = np.any(axes, axis=-1)
    count = int(rows.sum())
    dt[rows] = 2.0 ** -np.arange(4, 9)[np.arange(count) % 5]
    for schedule in candidates + [theta_prev]:
        for values, step, limit in ((schedule.mass, 64, 1e3), (schedule.damping, 4, 1e4)):
            with np.errstate(all="ignore"):
                snapped = np.clip(np.round(values[axes] * step) / step, -limit, limit)
            values[axes] = np.where(np.isfinite(values[axes]), snapped, values[axes])
    theta_prev.mass[axes] = np.clip(theta_prev.mass, 0.125, _box(config, "mass_max"))[axes]
    theta_prev.damping[axes] = np.clip(theta_prev.damping, _box(config, "damping_min"), damping_max)[axes]
    return candidates, theta_prev, dt, count


# ------------------------------------------------------------------------------------------ the cases

class Case(NamedTuple):
    """One function pair and how to draw its arguments (a tuple of float64/int32/bool numpy arrays)."""

    jax_fn: Callable
    numpy_fn: Callable
    draw: Callable  # (rng, n, config) -> args
    uses_config: bool = True


def _draw_margin(rng, n, config):
    theta_prev = draw_box_schedule(rng, n, config)
    (theta0,), theta_prev, dt, _ = _snap_margin_cases([draw_candidate(rng, n, theta_prev, config)], theta_prev,
                                                      draw_dt(rng, n, config), config)
    return theta0, theta_prev, dt


def draw_margin_args(rng, n, config=CONFIG):
    """The margin of in-box schedules, as the shield evaluates it (of order 1000 at most, or -M/dt)."""
    theta0, theta_prev, dt = _draw_margin(rng, n, config)
    return (np.clip(theta0.mass, config.mass_min, config.mass_max),
            np.clip(theta0.damping, config.damping_min, config.damping_max), theta_prev.mass, dt)


def draw_clip_args(rng, n, config=CONFIG):
    return (draw_candidate(rng, n, draw_box_schedule(rng, n, config), config),)


def draw_project_args(rng, n, config=CONFIG):
    return _draw_margin(rng, n, config)


def draw_drop_args(rng, n, config=CONFIG):
    theta, theta_prev, dt = _draw_margin(rng, n, config)
    return Schedule(*(np.clip(v, lo, hi) for v, lo, hi in zip(
        theta, (config.mass_min, config.damping_min, config.stiffness_min),
        (config.mass_max, config.damping_max, config.stiffness_max)))), theta_prev, dt


def _envelopes(rng, n, config):
    position, velocity = draw_position_velocity(rng, n, config, nonfinite=0)
    return (np.abs(position) + _box(config, "position_pad"), np.abs(velocity) + _box(config, "velocity_pad"))


def draw_active_storage_args(rng, n, config=CONFIG):
    theta_prev = draw_box_schedule(rng, n, config)
    return (draw_candidate(rng, n, theta_prev, config, nonfinite=0), theta_prev) + _envelopes(rng, n, config)


def draw_damping_credit_args(rng, n, config=CONFIG):
    velocity = draw_position_velocity(rng, n, config, nonfinite=0)[1]
    return draw_box_schedule(rng, n, config), velocity, draw_dt(rng, n, config)


def draw_tank_args(rng, n, config=CONFIG):
    theta_prev = draw_box_schedule(rng, n, config)
    theta_pass = draw_candidate(rng, n, theta_prev, config, nonfinite=0)
    theta_pass = Schedule(*(np.clip(v, lo, hi) for v, lo, hi in zip(
        theta_pass, (config.mass_min, config.damping_min, config.stiffness_min),
        (config.mass_max, config.damping_max, config.stiffness_max))))
    energy = _pick(rng, n, [rng.uniform(config.tank_min, config.tank_max, n), np.full(n, config.tank_min),
                            np.full(n, config.tank_max)], [0.7, 0.15, 0.15])
    credit = _pick(rng, n, [np.zeros(n), rng.uniform(0, 5, n), _log_uniform(rng, 1e-6, 1e-2, n)], [0.3, 0.5, 0.2])
    return (theta_pass, theta_prev, energy, credit) + _envelopes(rng, n, config)


def draw_recovery_args(rng, n, config=CONFIG):
    theta_prev = draw_candidate(rng, n, draw_box_schedule(rng, n, config), config, nonfinite=0.02)
    return theta_prev, rng.random(n) < 0.5


def draw_governor_args(rng, n, config=CONFIG):
    time_s = rng.uniform(1, 100, n)
    return (draw_governor(rng, n), draw_wrench(rng, n), time_s - draw_age(rng, n, config.stale_wrench_s),
            rng.random(n) < 0.9, rng.random(n) < 0.9, time_s, draw_dt(rng, n, config))


def draw_gate_args(rng, n, config=CONFIG):
    time_s = rng.uniform(1, 100, n)
    state = draw_state(rng, n, time_s, config)
    inputs = draw_inputs(rng, n, state, time_s, config)
    return state, inputs._replace(time_s=time_s)


def draw_state_valid_args(rng, n, config=CONFIG):
    time_s = rng.uniform(1, 100, n)
    position, velocity = draw_position_velocity(rng, n, config)
    return position, velocity, time_s - draw_age(rng, n, config.stale_state_s), time_s


def draw_storage_args(rng, n, config=CONFIG):
    theta = draw_candidate(rng, n, draw_box_schedule(rng, n, config), config, nonfinite=0.02)
    return (theta,) + draw_position_velocity(rng, n, config)


def draw_residual_args(rng, n, config=CONFIG):
    theta_prev = draw_box_schedule(rng, n, config)
    prev_position, prev_velocity = draw_position_velocity(rng, n, config, nonfinite=0)
    position, velocity = draw_position_velocity(rng, n, config, nonfinite=0)
    return (theta_prev, prev_position, prev_velocity, position, velocity, draw_wrench(rng, n, 0),
            draw_dt(rng, n, config))


def draw_shield_step_args(rng, n, config=CONFIG):
    time_s = rng.uniform(1, 100, n)
    state = draw_state(rng, n, time_s, config)
    inputs = draw_inputs(rng, n, state, time_s, config)
    # The projection's own boundary (see _snap_margin_cases), for the fresh and the latched candidate; rows
    # with an invalid dt or time discard the projection, so they are left alone.
    with np.errstate(invalid="ignore"):
        dt_ok = (np.isfinite(inputs.dt_s) & (inputs.dt_s > 0) & (inputs.dt_s <= config.stale_command_s)
                 & np.isfinite(inputs.time_s))
    (fresh, latched), theta_prev, dt, _ = _snap_margin_cases(
        [inputs.proposal.theta, state.cache.theta], state.theta, np.where(dt_ok, inputs.dt_s, config.dt_s),
        config, allowed=dt_ok, after_tank=True)
    inputs = inputs._replace(proposal=inputs.proposal._replace(theta=fresh), dt_s=np.where(dt_ok, dt, inputs.dt_s))
    return state._replace(theta=theta_prev, cache=state.cache._replace(theta=latched)), inputs


def draw_admittance_args(rng, n, config=CONFIG):
    theta = draw_box_schedule(rng, n, config)
    position, velocity = draw_position_velocity(rng, n, config)
    scale = _pick(rng, n, [np.ones(n), rng.uniform(0, 1, n), np.zeros(n), rng.uniform(-1, 2, n),
                           np.full(n, np.nan), np.full(n, np.inf)], [0.4, 0.3, 0.1, 0.1, 0.05, 0.05])
    return theta, position, velocity, draw_wrench(rng, n), draw_dt(rng, n, config, invalid=0.1), scale


CASES = {
    "margin": Case(energy_jax.margin, energy_np.margin, draw_margin_args, uses_config=False),
    "clip_to_box": Case(energy_jax.clip_to_box, energy_np.clip_to_box, draw_clip_args),
    "drop_short_mass_jumps": Case(shield_jax.drop_short_mass_jumps, shield_np.drop_short_mass_jumps,
                                  draw_drop_args),
    "project": Case(shield_jax.project, shield_np.project, draw_project_args),
    "active_storage": Case(energy_jax.active_storage, energy_np.active_storage, draw_active_storage_args,
                           uses_config=False),
    "damping_credit": Case(energy_jax.damping_credit, energy_np.damping_credit, draw_damping_credit_args,
                           uses_config=False),
    "tank_update": Case(shield_jax.tank_update, shield_np.tank_update, draw_tank_args),
    "recovery": Case(shield_jax.recovery, shield_np.recovery, draw_recovery_args),
    "governor_step": Case(shield_jax.governor_step, shield_np.governor_step, draw_governor_args),
    "gate": Case(shield_jax.gate, shield_np.gate, draw_gate_args),
    "state_valid": Case(shield_jax.state_valid, shield_np.state_valid, draw_state_valid_args),
    "storage": Case(energy_jax.storage, energy_np.storage, draw_storage_args, uses_config=False),
    "fixed_parameter_residual": Case(energy_jax.fixed_parameter_residual, energy_np.fixed_parameter_residual,
                                     draw_residual_args, uses_config=False),
    "shield_step": Case(shield_jax.shield_step, shield_np.shield_step, draw_shield_step_args),
    "admittance_step": Case(admittance_jax.admittance_step, admittance_np.admittance_step, draw_admittance_args,
                            uses_config=False),
}

# Which configurations each config-dependent function is checked under (the switches it reads).
CASE_CONFIGS = {
    "clip_to_box": ["default"],
    "drop_short_mass_jumps": ["default"],
    "project": ["default", "no_box", "no_margin"],
    "tank_update": ["default", "no_tank"],
    "recovery": ["default"],
    "governor_step": ["default"],
    "gate": ["default", "no_gate"],
    "state_valid": ["default"],
    "shield_step": list(CONFIGS),
}


def case_ids():
    """(function name, config name) pairs, config None for the functions that take no config."""
    return [(name, config) for name, case in CASES.items()
            for config in (CASE_CONFIGS[name] if case.uses_config else [None])]


# --------------------------------------------------------------------------------------------- helpers

def cast(tree, dtype):
    """Float leaves to `dtype`; int32 and bool leaves as they are."""
    return jax.tree.map(lambda x: np.asarray(x, dtype) if np.asarray(x).dtype.kind == "f" else np.asarray(x), tree)


@functools.lru_cache(maxsize=None)
def jax_batched(name, config_name):
    case = CASES[name]
    fn = functools.partial(case.jax_fn, CONFIGS[config_name]) if case.uses_config else case.jax_fn
    return jax.jit(jax.vmap(fn))


def numpy_batched(name, config_name):
    case = CASES[name]
    return functools.partial(case.numpy_fn, CONFIGS[config_name]) if case.uses_config else case.numpy_fn


def run_both(name, config_name, args):
    """The JAX result (numpy leaves) and the numpy port's, for the same batched arguments."""
    expected = jax.tree.map(np.asarray, jax_batched(name, config_name)(*jax.tree.map(jnp.asarray, args)))
    with np.errstate(all="ignore"):
        actual = numpy_batched(name, config_name)(*args)
    return actual, expected


def assert_fields_match(actual, expected, dtype, label="", tolerance=None):
    """Every leaf, by path: same dtype; floats within (rtol, atol), NaN where NaN; ints and bools equal."""
    rtol, atol = tolerance or TOLERANCE[np.dtype(dtype)]
    actual_leaves = jax.tree_util.tree_flatten_with_path(actual)[0]
    expected_leaves = jax.tree_util.tree_flatten_with_path(expected)[0]
    assert ([jax.tree_util.keystr(p) for p, _ in actual_leaves]
            == [jax.tree_util.keystr(p) for p, _ in expected_leaves]), label
    for (path, a), (_, e) in zip(actual_leaves, expected_leaves):
        where = f"{label}{jax.tree_util.keystr(path)}"
        a, e = np.asarray(a), np.asarray(e)
        assert a.dtype == e.dtype, f"{where}: dtype {a.dtype}, JAX gives {e.dtype}"
        a = np.broadcast_to(a, e.shape)
        if e.dtype.kind == "f":
            field = getattr(path[-1], "name", "") if path else label.split("[")[0]
            floor = max(atol, 8 * np.finfo(e.dtype).eps * CANCELLATION_SCALE.get(field, 0.0)) if rtol else 0.0
            np.testing.assert_allclose(a, e, rtol=rtol, atol=floor, equal_nan=True, err_msg=where)
        else:
            np.testing.assert_array_equal(a, e, err_msg=where)


@pytest.fixture(params=[np.float32, np.float64], ids=["float32", "float64"])
def dtype(request):
    """The float dtype of a test; float64 runs JAX under `jax.enable_x64`, restored afterwards."""
    with jax.enable_x64(request.param == np.float64):
        yield np.dtype(request.param)


# ----------------------------------------------------------------------------------------------- tests

@pytest.mark.parametrize("name,config_name", case_ids(), ids=lambda v: str(v))
def test_numpy_port_matches_jax_field_by_field(name, config_name, dtype):
    config = CONFIGS[config_name or "default"]
    rng = np.random.default_rng([SEED, list(CASES).index(name), dtype.itemsize])
    args = cast(CASES[name].draw(rng, NUM_VECTORS, config), dtype)
    actual, expected = run_both(name, config_name, args)
    assert_fields_match(actual, expected, dtype, f"{name}[{config_name}]")


def test_init_and_missing_proposal_match_jax(dtype):
    assert_fields_match(shield_np.shield_init(CONFIG, dtype),
                        jax.tree.map(np.asarray, shield_jax.shield_init(CONFIG, dtype)), dtype, "shield_init")
    assert_fields_match(shield_np.missing_proposal(dtype),
                        jax.tree.map(np.asarray, shield_jax.missing_proposal(dtype)), dtype, "missing_proposal")


def test_one_sample_matches_the_batch(dtype):
    """Unbatched calls (numpy scalars, (6,) arrays) give the batched results row by row, bit for bit."""
    n = 64
    rng = np.random.default_rng([SEED, 99])
    args = cast(draw_shield_step_args(rng, n, CONFIG), dtype)
    batch = shield_np.shield_step(CONFIG, *args)
    for row in range(n):
        one = shield_np.shield_step(CONFIG, *jax.tree.map(lambda x: x[row], args))
        assert_fields_match(one, jax.tree.map(lambda x: x[row], batch), dtype, f"row {row}", tolerance=(0, 0))


def test_nonfinite_schedules_with_the_gate_off_match_unbatched_jax(dtype):
    """With the gate off, NaN/inf schedules propagate as in JAX run one sample at a time (`jax.jit`).

    Under `jax.vmap` over ~1000 samples XLA on CPU drops NaN inside min/max reductions (openxla/xla#21461),
    so those rows are compared with the unbatched JAX function instead; the numpy port follows IEEE there.
    """
    n = 48
    for config_name in ("no_gate", "nothing"):
        config = CONFIGS[config_name]
        rng = np.random.default_rng([SEED, 7, dtype.itemsize])
        time_s = rng.uniform(1, 100, n)
        state = draw_state(rng, n, time_s, config)
        inputs = draw_inputs(rng, n, state, time_s, config)
        theta = draw_candidate(rng, n, state.theta, config, nonfinite=1.0)
        state, inputs = cast((state, inputs._replace(proposal=inputs.proposal._replace(theta=theta))), dtype)
        with np.errstate(all="ignore"):
            actual = shield_np.shield_step(config, state, inputs)
        one_sample = jax.jit(functools.partial(shield_jax.shield_step, config))
        rows = [jax.tree.map(np.asarray, one_sample(*jax.tree.map(lambda x: jnp.asarray(x[row]), (state, inputs))))
                for row in range(n)]
        expected = jax.tree.map(lambda *leaves: np.stack(leaves), *rows)
        assert_fields_match(actual, expected, dtype, f"shield_step[{config_name}]")
        assert np.isnan(expected[1].margin_min).any() and np.isnan(expected[1].tank_charge).any()


def test_draws_cover_every_branch():
    """The random draws reach every branch of the shield (checked on the numpy port, float64)."""
    rng = np.random.default_rng([SEED, 1])
    with np.errstate(all="ignore"):
        state, trace = shield_np.shield_step(CONFIG, *draw_shield_step_args(rng, NUM_VECTORS, CONFIG))
        governor_args = draw_governor_args(rng, NUM_VECTORS, CONFIG)
        governed = shield_np.governor_step(CONFIG, *governor_args)
        theta0, theta_prev, dt = draw_project_args(rng, NUM_VECTORS, CONFIG)
        projected = shield_np.project(CONFIG, theta0, theta_prev, dt)
        tank = shield_np.tank_update(CONFIG, *draw_tank_args(rng, NUM_VECTORS, CONFIG))
        ported = admittance_np.admittance_step(*draw_admittance_args(rng, NUM_VECTORS, CONFIG))
    for values, codes in ((trace.candidate, CandidateKind), (trace.governor_mode, GovernorMode),
                          (governed.mode, GovernorMode)):
        assert set(np.unique(values)) == {int(c) for c in codes}
    for mask, flags in ((trace.gate_reasons, GateReason), (trace.governor_events, GovernorEvent),
                        (governed.events, GovernorEvent)):
        for flag in flags:
            if flag:
                assert np.any(mask & flag), flag
    assert np.any(trace.accepted) and np.any(trace.latched) and np.any(~trace.dt_ok) and np.any(trace.terminated)
    assert np.any(trace.recovery) and np.any(trace.stage != 0) and np.any(trace.residual != 0)
    assert np.any(tank.beta == 0) and np.any((trace.beta > 0) & (trace.beta < 0.1))
    for beta in (trace.beta, tank.beta):
        assert np.any((beta > 0) & (beta < 1)) and np.any(beta == 1)
    assert np.any(tank.tank_charge == 0) and np.any(tank.tank_energy == CONFIG.tank_min)
    # Alg. 2: margin-short axes whose damping is raised inside the box, and axes whose mass jump is cut.
    clipped = energy_np.clip_to_box(CONFIG, theta0)
    short = energy_np.margin(clipped.mass, clipped.damping, theta_prev.mass, dt) < 2 * CONFIG.d_margin
    raised = short & (projected.damping > clipped.damping) & (projected.damping < CONFIG.damping_max[0])
    cut = short & (projected.mass < clipped.mass) & (projected.mass > theta_prev.mass)
    assert raised.sum() > 100 and cut.sum() > 100 and np.sum(~short) > 100
    assert np.any(np.isnan(theta0.mass)) and np.any(np.abs(theta0.mass) > 1e6)
    # The governor escalates, drops a mode whose dwell ran out, and keeps a latched one with dwell left.
    previous, remaining = governor_args[0].mode, governor_args[0].latch_remaining_s - governor_args[-1]
    kept = ((governed.mode == previous) & (previous != GovernorMode.STOP)
            & (governed.state.latch_remaining_s == remaining))
    assert np.sum(governed.mode > previous) > 100 and np.sum(governed.mode < previous) > 100 and kept.sum() > 100
    assert np.any(ported.velocity == 0) and np.any(ported.residual == 0) and np.any(ported.residual < 0)


def draw_sequence(rng, steps, config=CONFIG, kind="calm") -> ShieldInput:
    """A 250 Hz input sequence (leading axis: time) for the scan test.

    kinds: "calm" (fresh proposals at 10 Hz, latched in between), "forces" (soft, hard, impact and
    sustained lateral loads), "faults" (stale and non-finite wrench and state, invalid dt and time, a
    hold that times out), "hostile" (stale, late, non-finite, out-of-context and rebinding proposals).
    Proposal masses stay in [0.5, 2.5] and damping in [300, 480], so that no mass jump is margin-short:
    the raise and the cut land on rounding-decided boundaries (`_snap_margin_cases`), which the batched
    tests cover on a dyadic grid, and a flip there would make the rest of a sequence incomparable.
    """
    dt_true = config.dt_s * (1 + rng.uniform(-0.05, 0.05, steps))
    time_s = 5.0 + np.cumsum(dt_true)
    dt_s = dt_true.copy()
    arrives = (np.arange(steps) % 25 == 0) | (rng.random(steps) < 0.03)
    theta = Schedule(rng.uniform(0.5, 2.5, (steps, 6)), rng.uniform(300, 480, (steps, 6)),
                     rng.uniform(0, 1500, (steps, 6)))
    latency = rng.uniform(0.01, 0.15, steps)
    issued = time_s - latency - rng.uniform(0, 0.05, steps)
    proposal = Proposal(present=arrives, binding=np.zeros(steps, np.int32), target_offset=np.zeros((steps, 3)),
                        stage=np.minimum(np.arange(steps) // 60, config.num_stages - 1).astype(np.int32),
                        recovery_cue=rng.random(steps) < 0.05, theta=theta, issued_s=issued,
                        received_s=issued + latency, context_id=np.zeros(steps, np.int32),
                        binding_valid=np.ones(steps, bool), source_id=np.full(steps, 3, np.int32))
    lateral = np.abs(np.cumsum(rng.normal(0, 0.3, steps))) % 12
    angle = rng.uniform(0, 2 * np.pi, steps)
    wrench = np.stack([lateral * np.cos(angle), lateral * np.sin(angle), rng.normal(-5, 1, steps),
                       *rng.normal(0, 0.15, (3, steps))], axis=-1)
    wrench_stamp = time_s - rng.uniform(0, 0.01, steps)
    position = np.clip(np.cumsum(rng.normal(0, 1e-3, (steps, 6)), axis=0), -0.09, 0.09)
    velocity = np.clip(rng.normal(0, 0.05, (steps, 6)), -0.9, 0.9)
    state_stamp = time_s - rng.uniform(0, 0.01, steps)
    if kind == "forces":
        window = slice(40, 240)  # a sustained 12 N lateral load for 0.8 s: the impulse passes 6 N s -> retreat
        wrench[window, 0], wrench[window, 1] = 12.0 + rng.normal(0, 0.3, 200), 0.0
        wrench[[10, 22, 34], 2] -= 40.0  # impacts (40 N in one sample)
        wrench[70:76, 1] = 16.0  # soft lateral force
        wrench[90:94, 3] = 1.5  # soft torque
        wrench[280, 0] = 30.0  # hard: stop
    elif kind == "faults":
        wrench_stamp[rng.choice(140, 10, replace=False)] -= 0.2  # stale samples: hold
        wrench[rng.choice(140, 5, replace=False), rng.integers(0, 6, 5)] = np.nan
        wrench_stamp[150:] = wrench_stamp[150]  # the sensor freezes: hold, then a timeout stop
        state_stamp[rng.choice(np.arange(260, steps), 5, replace=False)] -= 0.2
        dt_s[[265, 275, 285]] = [0.0, np.nan, -0.004]
        time_s[290] = np.nan
    elif kind == "hostile":
        every = rng.random(steps) < 0.5
        proposal = proposal._replace(present=arrives | every)
        bad = rng.integers(0, 5, steps)
        theta.mass[bad == 0, 2] = np.nan
        proposal.issued_s[bad == 1] -= 0.5  # stale
        proposal.received_s[bad == 2] = proposal.issued_s[bad == 2] + 0.25  # late
        proposal.context_id[bad == 3] = 7
        proposal.binding[bad == 4] = rng.integers(1, 3, int((bad == 4).sum()))  # rebinding after the lock
    return ShieldInput(proposal=proposal, wrench=wrench, wrench_stamp_s=wrench_stamp, position=position,
                       velocity=velocity, state_stamp_s=state_stamp, time_s=time_s, dt_s=dt_s,
                       context_id=np.zeros(steps, np.int32), num_bindings=np.full(steps, 3, np.int32))


SEQUENCE_KINDS = ("calm", "forces", "faults", "hostile")


def run_sequence_jax(config, state, sequence):
    """`lax.scan` of `shield_step` over the leading axis; returns (states, traces), both stacked."""
    def body(carry, inputs):
        new_state, trace = shield_jax.shield_step(config, carry, inputs)
        return new_state, (new_state, trace)
    return jax.lax.scan(body, state, sequence)[1]


def run_sequence_numpy(config, state, sequence):
    """A Python loop of the numpy `shield_step`, one sample at a time; returns (states, traces), stacked."""
    steps = np.shape(sequence.time_s)[0]
    outputs = []
    for k in range(steps):
        state, trace = shield_np.shield_step(config, state, jax.tree.map(lambda x: x[k], sequence))
        outputs.append((state, trace))
    return jax.tree.map(lambda *leaves: np.stack(leaves), *outputs)


def test_scanned_sequences_match_a_numpy_loop(dtype):
    """300 samples of lax.scan(shield_step) vs the numpy loop, per sequence kind: every state and trace."""
    steps = 300
    sequences = [cast(draw_sequence(np.random.default_rng([SEED, 3, i]), steps, CONFIG, kind), dtype)
                 for i, kind in enumerate(SEQUENCE_KINDS)]
    batched = jax.tree.map(lambda *leaves: jnp.stack(leaves), *sequences)
    init = shield_jax.shield_init(CONFIG, dtype)
    scanned = jax.jit(jax.vmap(functools.partial(run_sequence_jax, CONFIG), in_axes=(None, 0)))(init, batched)
    scanned = jax.tree.map(np.asarray, scanned)
    modes = set()
    for i, kind in enumerate(SEQUENCE_KINDS):
        expected = jax.tree.map(lambda x: x[i], scanned)
        actual = run_sequence_numpy(CONFIG, shield_np.shield_init(CONFIG, dtype), sequences[i])
        assert_fields_match(actual, expected, dtype, f"sequence[{kind}]",
                            tolerance=(SEQUENCE_RTOL[dtype], TOLERANCE[dtype][1]))
        modes |= set(np.unique(expected[1].governor_mode).tolist())
    assert modes == {int(m) for m in GovernorMode}


@pytest.mark.parametrize("bad_dt", [0.0, -0.004, np.nan, np.inf, -np.inf])
def test_strict_shield_step_raises_on_a_bad_dt_and_default_stops_like_jax(bad_dt):
    rng = np.random.default_rng([SEED, 5])
    state, inputs = draw_shield_step_args(rng, 4, CONFIG)
    one = jax.tree.map(lambda x: x[0], (state, inputs))
    one = (one[0], one[1]._replace(dt_s=np.float64(bad_dt)))
    with pytest.raises(ValueError, match=r"ShieldInput\.dt_s must be finite and > 0"):
        shield_np.shield_step(CONFIG, *one, strict=True)
    batch = (state, inputs._replace(dt_s=np.where(np.arange(4) == 2, bad_dt, inputs.dt_s)))
    with pytest.raises(ValueError, match=r"ShieldInput\.dt_s"):
        shield_np.shield_step(CONFIG, *batch, strict=True)
    new_state, trace = shield_np.shield_step(CONFIG, *one)
    assert not trace.dt_ok and trace.governor_mode == GovernorMode.STOP and trace.terminated
    assert all(np.array_equal(a, b) for a, b in zip(trace.theta, one[0].theta))


def test_strict_shield_step_accepts_a_long_dt_and_stops():
    """dt over stale_command_s is not a boundary error: it stops the governor, strict or not."""
    rng = np.random.default_rng([SEED, 6])
    state, inputs = jax.tree.map(lambda x: x[0], draw_shield_step_args(rng, 2, CONFIG))
    _, trace = shield_np.shield_step(CONFIG, state, inputs._replace(dt_s=np.float64(1.0)), strict=True)
    assert not trace.dt_ok and trace.governor_mode == GovernorMode.STOP


def test_margin_snapping_changes_only_boundary_axes():
    """`_snap_margin_cases` touches only the rows whose projection lands on a boundary, and there only the
    boundary axes and dt: about 38 % of the rows for `project` (cuts), 67 % for `shield_step` (any short
    axis, the tank re-rounds), while about half of the axes in touched rows keep their drawn values."""
    rng = np.random.default_rng([SEED, 8])
    theta_prev = draw_box_schedule(rng, NUM_VECTORS)
    theta0 = draw_candidate(rng, NUM_VECTORS, theta_prev)
    dt = draw_dt(rng, NUM_VECTORS)
    for after_tank, (low, high) in ((False, (0.25, 0.5)), (True, (0.5, 0.8))):
        (snapped,), prev, new_dt, rows = _snap_margin_cases([theta0], theta_prev, dt, after_tank=after_tank)
        changed = dt != new_dt
        assert rows == changed.sum() and low * NUM_VECTORS < rows < high * NUM_VECTORS, rows
        for before, after in zip(theta0 + theta_prev, snapped + prev):
            np.testing.assert_array_equal(before[~changed], after[~changed])
        kept = np.mean(snapped.mass[changed] == theta0.mass[changed])
        assert 0.3 < kept < 0.9, kept
