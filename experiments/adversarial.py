"""The adversarial distribution of the sampled contract check (Table 1, top).

Owns `sample_state` (a previous shield state that satisfies the theorem's assumptions) and `sample_input`
(one adversarial sample of everything the shield reads), both pure JAX functions of a key, batched with
`vmap`. The distribution, per sample:

Previous state (A2, A5 hold, as the theorem assumes of the previous applied command):
  theta_{k-1}: M and D log-uniform over their boxes, K uniform over its box; 10% of axes at a box edge.
  E_{k-1}: 50% uniform on [E_min, E_max], 25% exactly E_min, 25% within 0.05 of E_min (an empty tank).
  stage uniform over the stages, binding -1 or a valid index, a cached proposal in 50%.
  Governor: 80% SAFE, else SOFT, IMPACT or RETREAT with some dwell left; impulses up to 1.05x their limit.

Proposal schedule theta_hat: each of the 18 entries drawn independently from the finite mixture
  40% plausible: uniform on [0.5 lo, 1.5 hi] of its box (so often just outside);
  25% margin edge (mass only; other entries plausible): M_{k-1} + 2 dt (D_hat - d_margin) u, u ~ U(0.5, 2),
      i.e. a mass jump around what the proposed damping can back (about half are inadmissible);
  15% any magnitude: +-10^U(-6, 6);   5% zero;   5% sign-flipped previous value;   5% at a box edge;
   5% +-1e30;
  then, in 20% of the proposals, each entry is replaced with probability 0.2 (at least one entry) by NaN,
  +inf or -inf.
Proposal metadata: missing 10%. Age now - issued: 82% U(0, 0.25) s, 8% U(0.3, 5) s (stale),
  3% negative (future), 2% NaN, 5% U(0.25, 0.35) (around the limit). Latency received - issued: 90%
  U(0, min(age, 0.15)) s, 6% U(0.2, 1) s (service timeout), 2% negative, 2% received after now. Context id wrong 5%;
  binding invalid flag 3%, out of range 3%, a switch to
  another target 10% (rejected once the binding is locked); stage out of range 3%; recovery cue 10%.
Measurements (`measurement_faults=True`): wrench ~ N(0, 4 N / 0.3 N m) per axis, 2% of samples x20 (hard
  events), 1% NaN, 1% inf; wrench age 96% U(0, 0.04) s, 4% U(0.05, 1) s (stale). Pose/velocity uniform
  inside 0.8x their limits, 1.5% NaN, 1.5% beyond the limits; state age like the wrench's.
dt: 90% nominal x U(0.9, 1.1), 2% tiny (1e-7 s), 2% at the stale-command limit, 1.5% zero, 1.5%
  negative, 1% huge (1e6 s), 1% NaN, 1% +inf.
With `measurement_faults=False` (the scanned sequences, so that one fault does not stop the rest of a run)
  dt is nominal x U(0.9, 1.1) or tiny, the wrench N(0, 1.5 N / 0.1 N m) and fresh, and the state valid;
  the proposals stay adversarial.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from paco_jax.config import GovernorMode, ShieldConfig
from paco_jax.shield import shield_init
from paco_jax.types import Proposal, ProposalCache, Schedule, ShieldInput, ShieldState

NUM_BINDINGS = 3  # targets in the sampled task (several ports)
CONTEXT_ID = 7


def _choose(key, probabilities, options, shape=()):
    """Per element of `shape`, pick one of `options` (arrays broadcastable to shape) by probability."""
    index = jax.random.choice(key, len(options), shape=shape, p=jnp.asarray(probabilities))
    stacked = jnp.stack([jnp.broadcast_to(o, shape) for o in options])
    return jnp.take_along_axis(stacked, index[None], axis=0)[0]


def _log_uniform(key, low, high, shape, dtype):
    u = jax.random.uniform(key, shape, dtype)
    return jnp.exp(jnp.log(low) + u * (jnp.log(high) - jnp.log(low)))


def _box_sample(key, config: ShieldConfig, dtype) -> Schedule:
    k_mass, k_damp, k_stiff, k_edge, k_side = jax.random.split(key, 5)
    lo_m, hi_m = jnp.asarray(config.mass_min, dtype), jnp.asarray(config.mass_max, dtype)
    lo_d, hi_d = jnp.asarray(config.damping_min, dtype), jnp.asarray(config.damping_max, dtype)
    lo_k, hi_k = jnp.asarray(config.stiffness_min, dtype), jnp.asarray(config.stiffness_max, dtype)
    mass = _log_uniform(k_mass, lo_m, hi_m, (6,), dtype)
    damping = _log_uniform(k_damp, lo_d, hi_d, (6,), dtype)
    stiffness = lo_k + jax.random.uniform(k_stiff, (6,), dtype) * (hi_k - lo_k)
    edge = jax.random.uniform(k_edge, (3, 6)) < 0.1
    high = jax.random.bernoulli(k_side, 0.5, (3, 6))
    pick = lambda i, v, lo, hi: jnp.where(edge[i], jnp.where(high[i], hi, lo), v)  # noqa: E731
    return Schedule(pick(0, mass, lo_m, hi_m), pick(1, damping, lo_d, hi_d), pick(2, stiffness, lo_k, hi_k))


def sample_state(config: ShieldConfig, key, time_s, dtype=None) -> ShieldState:
    """A previous shield state satisfying the theorem's assumptions (boxes, tank, finite)."""
    base = shield_init(config, dtype)
    dtype = base.tank_energy.dtype
    keys = jax.random.split(key, 13)
    theta = _box_sample(keys[0], config, dtype)
    tank_min, tank_max = config.tank_min, config.tank_max
    energy = _choose(keys[1], [0.5, 0.25, 0.25], [
        jax.random.uniform(keys[2], (), dtype, tank_min, tank_max), jnp.asarray(tank_min, dtype),
        jax.random.uniform(keys[3], (), dtype, tank_min, tank_min + 0.05)])
    mode = _choose(keys[4], [0.8, 0.1, 0.05, 0.05], [jnp.int32(m) for m in (
        GovernorMode.SAFE, GovernorMode.SOFT, GovernorMode.IMPACT, GovernorMode.RETREAT)])
    governor = base.governor._replace(
        mode=mode,
        latch_remaining_s=jnp.where(mode > 0, jax.random.uniform(keys[5], (), dtype, 0, 0.2), 0).astype(dtype),
        lateral_impulse=jax.random.uniform(keys[6], (), dtype, 0, 1.05 * config.lateral_impulse_ns),
        torque_impulse=jax.random.uniform(keys[7], (), dtype, 0, 1.05 * config.torque_impulse_nms),
        last_force=jax.random.normal(keys[8], (3,), dtype) * 6, has_last_force=jnp.asarray(True))
    stage = jax.random.randint(keys[9], (), 0, config.num_stages, jnp.int32)
    has_cache = jax.random.bernoulli(keys[10], 0.5)
    cache = ProposalCache(valid=has_cache, theta=_box_sample(keys[11], config, dtype),
                          binding=jnp.int32(0), target_offset=jnp.zeros(3, dtype), stage=stage,
                          recovery_cue=jnp.asarray(False),
                          issued_s=(time_s - jax.random.uniform(keys[12], (), dtype, 0, 0.4)).astype(dtype),
                          context_id=jnp.int32(CONTEXT_ID), source_id=jnp.int32(1))
    binding = jnp.where(has_cache, jnp.int32(0), jnp.int32(-1))
    return base._replace(theta=theta, tank_energy=energy.astype(dtype), stage=stage, binding=binding,
                         cache=cache, governor=governor)


def _adversarial_entries(key, low, high, prev, dtype, edge_mass=None):
    """One finite schedule component (6 entries) from the mixture in the module docstring."""
    keys = jax.random.split(key, 5)
    low, high = jnp.asarray(low, dtype), jnp.asarray(high, dtype)
    plausible = 0.5 * low + jax.random.uniform(keys[0], (6,), dtype) * (1.5 * high - 0.5 * low)
    magnitude = 10.0 ** jax.random.uniform(keys[1], (6,), dtype, -6, 6)
    sign = jnp.where(jax.random.bernoulli(keys[2], 0.5, (6,)), 1, -1).astype(dtype)
    edge = jnp.where(jax.random.bernoulli(keys[3], 0.5, (6,)), high, low)
    options = [plausible, edge_mass if edge_mass is not None else plausible, sign * magnitude,
               jnp.zeros(6, dtype), -prev, edge, jnp.asarray(1e30, dtype) * sign]
    probabilities = [0.40, 0.25, 0.15, 0.05, 0.05, 0.05, 0.05]
    return _choose(keys[4], probabilities, options, (6,)).astype(dtype)


def _corrupt(key, theta: Schedule) -> Schedule:
    """In 30% of proposals, replace entries (each w.p. 0.2, at least one) by NaN, +inf or -inf."""
    k_kind, k_mask, k_first, k_value = jax.random.split(key, 4)
    dtype = theta.mass.dtype
    mask = jax.random.bernoulli(k_mask, 0.2, (3, 6)) | (jnp.arange(18).reshape(3, 6) == jax.random.randint(
        k_first, (), 0, 18))
    mask = mask & jax.random.bernoulli(k_kind, 0.2)
    bad = _choose(k_value, [1 / 3, 1 / 3, 1 / 3], [jnp.asarray(v, dtype) for v in (jnp.nan, jnp.inf, -jnp.inf)],
                  (3, 6))
    return Schedule(*(jnp.where(mask[i], bad[i], entry) for i, entry in enumerate(theta)))


def sample_input(config: ShieldConfig, key, state: ShieldState, time_s, measurement_faults: bool = True
                 ) -> ShieldInput:
    """One adversarial shield input at runtime clock `time_s`, for the previous state `state`."""
    dtype = state.tank_energy.dtype
    keys = jax.random.split(key, 25)
    u = lambda k, lo, hi, shape=(): jax.random.uniform(k, shape, dtype, lo, hi)  # noqa: E731
    nominal = config.dt_s
    dt_probabilities = [0.90, 0.02, 0.02, 0.015, 0.015, 0.01, 0.01, 0.01] if measurement_faults else [
        0.98, 0.02, 0, 0, 0, 0, 0, 0]
    dt = _choose(keys[0], dt_probabilities, [
        nominal * u(keys[1], 0.9, 1.1), jnp.asarray(1e-7, dtype), jnp.asarray(config.stale_command_s, dtype),
        jnp.zeros((), dtype), -nominal * u(keys[2], 0.1, 10.0), jnp.asarray(1e6, dtype),
        jnp.asarray(jnp.nan, dtype), jnp.asarray(jnp.inf, dtype)])
    edge_dt = jnp.where(jnp.isfinite(dt) & (dt > 0), dt, nominal)

    prev = state.theta
    damping = _adversarial_entries(keys[3], config.damping_min, config.damping_max, prev.damping, dtype)
    damping_min, damping_max = jnp.asarray(config.damping_min, dtype), jnp.asarray(config.damping_max, dtype)
    usable_damping = jnp.where(jnp.isfinite(damping), jnp.clip(damping, damping_min, damping_max), damping_min)
    edge_mass = prev.mass + 2 * edge_dt * (usable_damping - config.d_margin) * u(keys[4], 0.5, 2.0, (6,))
    mass = _adversarial_entries(keys[5], config.mass_min, config.mass_max, prev.mass, dtype, edge_mass)
    stiffness = _adversarial_entries(keys[6], config.stiffness_min, config.stiffness_max, prev.stiffness, dtype)

    age = _choose(keys[7], [0.82, 0.08, 0.03, 0.02, 0.05], [
        u(keys[8], 0, 0.25), u(keys[9], 0.3, 5.0), -u(keys[10], 0.01, 1.0), jnp.asarray(jnp.nan, dtype),
        u(keys[11], 0.25, 0.35)])
    issued = time_s - age
    latency = _choose(keys[12], [0.90, 0.06, 0.02, 0.02], [
        jnp.minimum(0.15, age) * u(keys[13], 0, 1), u(keys[14], 0.2, 1.0), -u(keys[15], 0.001, 0.1),
        age + u(keys[16], 0.001, 0.1)])
    flags = jax.random.uniform(keys[17], (6,))
    binding = jnp.where(flags[0] < 0.03, jnp.where(flags[1] < 0.5, -1, NUM_BINDINGS), flags[1] < 0.1)
    proposal = Proposal(
        present=flags[2] >= 0.10, binding=binding.astype(jnp.int32), target_offset=jnp.zeros(3, dtype),
        stage=jnp.where(flags[3] < 0.03, jnp.int32(config.num_stages),
                        jax.random.randint(keys[18], (), 0, config.num_stages, jnp.int32)),
        recovery_cue=flags[4] < 0.10, theta=_corrupt(keys[23], Schedule(mass, damping, stiffness)),
        issued_s=issued.astype(dtype),
        received_s=(issued + latency).astype(dtype),
        context_id=jnp.where(flags[5] < 0.05, jnp.int32(CONTEXT_ID + 1), jnp.int32(CONTEXT_ID)),
        binding_valid=jax.random.uniform(keys[19]) >= 0.03, source_id=jnp.int32(2))

    fault = lambda probability: measurement_faults and probability  # noqa: E731 (0 without faults)
    wrench_scale = jnp.asarray([4.0, 4.0, 4.0, 0.3, 0.3, 0.3] if measurement_faults else
                               [1.5, 1.5, 1.5, 0.1, 0.1, 0.1], dtype)
    wrench = jax.random.normal(keys[20], (6,), dtype) * wrench_scale
    wrench_kind = jax.random.uniform(keys[21], (2,))
    wrench = jnp.where(wrench_kind[0] < fault(0.02), wrench * 20, wrench)
    wrench = jnp.where(wrench_kind[0] > 1 - fault(0.01), jnp.nan,
                       jnp.where(wrench_kind[0] > 1 - fault(0.02), jnp.inf, wrench))

    def measurement_age(k):
        ka, kb, kc = jax.random.split(k, 3)
        return jnp.where(jax.random.uniform(ka) >= fault(0.04), u(kb, 0, 0.04), u(kc, 0.05, 1.0))

    k_pos, k_vel, k_bad, k_wage, k_sage = jax.random.split(keys[22], 5)
    position = u(k_pos, -0.8, 0.8, (6,)) * jnp.asarray(config.position_limit, dtype)
    velocity = u(k_vel, -0.8, 0.8, (6,)) * jnp.asarray(config.velocity_limit, dtype)
    bad = jax.random.uniform(k_bad, (2,))
    position = jnp.where(bad[0] < fault(0.015), jnp.nan,
                         jnp.where(bad[0] > 1 - fault(0.015), position * 2 / 0.8, position))
    velocity = jnp.where(bad[1] < fault(0.015), jnp.nan,
                         jnp.where(bad[1] > 1 - fault(0.015), velocity * 2 / 0.8, velocity))
    return ShieldInput(
        proposal=proposal,
        wrench=wrench, wrench_stamp_s=(time_s - measurement_age(k_wage)).astype(dtype), position=position,
        velocity=velocity, state_stamp_s=(time_s - measurement_age(k_sage)).astype(dtype),
        time_s=jnp.asarray(time_s, dtype), dt_s=dt.astype(dtype), context_id=jnp.int32(CONTEXT_ID),
        num_bindings=jnp.int32(NUM_BINDINGS))


def sample_batch(config: ShieldConfig, key, n: int, time_s=100.0, dtype=None):
    """`n` independent (previous state, adversarial input) pairs, batched on the leading axis."""
    k_state, k_input = jax.random.split(key)
    states = jax.vmap(lambda k: sample_state(config, k, time_s, dtype))(jax.random.split(k_state, n))
    inputs = jax.vmap(lambda k, s: sample_input(config, k, s, time_s))(jax.random.split(k_input, n), states)
    return states, inputs
