"""The shield's data: every state, input and trace record as a `typing.NamedTuple` of arrays.

NamedTuples are pytrees, so `jit`, `vmap` and `lax.scan` pass them through untouched, and the numpy port in
`hardware/` fills the same types with numpy arrays. This module imports neither JAX nor NumPy. Shapes are
given for one sample; batched code adds leading axes. "axes" means the trailing 6 axes
(x, y, z, rx, ry, rz) of `paco_jax.config`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

Array = Any  # a jax.Array or a numpy.ndarray


class Schedule(NamedTuple):
    """Diagonal admittance schedule theta = (M, D, K) of Eq. 1, each of shape (6,)."""

    mass: Array  # kg, kg m^2
    damping: Array  # N s/m, N m s/rad
    stiffness: Array  # N/m, N m/rad


class Proposal(NamedTuple):
    """Compliance prior u_hat = (b, s, r, theta, q) of Sec. Compliance Prior Interface.

    q (validity) is carried by `issued_s`, `received_s`, `context_id` and `binding_valid`.
    """

    present: Array  # bool: a proposal was delivered this sample (False: missing)
    binding: Array  # int32: semantic binding b, index of the target among the task's bindings
    target_offset: Array  # (3,) m: where the bound target is relative to its nominal position (what vision saw)
    stage: Array  # int32: proposed task stage s
    recovery_cue: Array  # bool: r, the source asks for recovery
    theta: Schedule  # proposed schedule theta_hat
    issued_s: Array  # time of the observation the proposal was computed from (runtime clock)
    received_s: Array  # time the proposal reached the runtime
    context_id: Array  # int32: task/instruction context the source saw
    binding_valid: Array  # bool: the source's own binding validity flag
    source_id: Array  # int32: which source produced it (recorded, never trusted)


class ShieldInput(NamedTuple):
    """Everything the shield reads at control sample k."""

    proposal: Proposal
    wrench: Array  # (6,) measured interaction wrench (Fx, Fy, Fz, Tx, Ty, Tz) acting on the port
    wrench_stamp_s: Array  # time the wrench was sampled
    position: Array  # (6,) x_k: offset from the contact reference
    velocity: Array  # (6,) v_k
    state_stamp_s: Array  # time the pose/velocity estimate was made
    time_s: Array  # the runtime clock now
    dt_s: Array  # Delta t_k, duration of the interval that ends now
    context_id: Array  # int32: the current task context
    num_bindings: Array  # int32: number of valid bindings (targets) in the task


class ProposalCache(NamedTuple):
    """The last accepted proposal (Alg. 1, line 4), reused as a latched target while still fresh."""

    valid: Array  # bool
    theta: Schedule
    binding: Array  # int32
    target_offset: Array  # (3,)
    stage: Array  # int32
    recovery_cue: Array  # bool
    issued_s: Array
    context_id: Array  # int32
    source_id: Array  # int32


class GovernorState(NamedTuple):
    """Force/torque governor memory."""

    mode: Array  # int32 GovernorMode currently latched
    latch_remaining_s: Array  # dwell left before the latched mode may drop
    hold_elapsed_s: Array  # time spent continuously in HOLD
    lateral_impulse: Array  # N s, leaky integral of |(Fx, Fy)|
    torque_impulse: Array  # N m s, leaky integral of |(Tx, Ty, Tz)|
    last_force: Array  # (3,) last valid force sample, for the impact rate
    has_last_force: Array  # bool


class ShieldState(NamedTuple):
    """Explicit shield state carried from sample k-1 to sample k."""

    theta: Schedule  # theta_{k-1}, the schedule applied over the interval ending now
    tank_energy: Array  # E_{k-1}
    stage: Array  # int32 task stage
    binding: Array  # int32 committed binding, -1 before the first accepted proposal
    target_offset: Array  # (3,) m: the committed binding's target correction (zeros before any)
    cache: ProposalCache
    governor: GovernorState
    prev_position: Array  # (6,) x_{k-1}, for the fixed-parameter residual
    prev_velocity: Array  # (6,) v_{k-1}
    prev_wrench: Array  # (6,) F_{k-1}: the wrench the port integrated over the interval ending now (0: held)
    has_prev: Array  # bool: prev_position/prev_velocity hold a valid sample
    terminated: Array  # bool: a safety stop happened; absorbing


class Trace(NamedTuple):
    """One sample's record (App. Runtime Gate), plus the quantities the contract check needs."""

    source_id: Array  # int32 proposal source of the candidate used (-1: none)
    candidate: Array  # int32 CandidateKind
    accepted: Array  # bool: g_k, the proposal received this sample passed the gate
    latched: Array  # bool: the candidate is the cached proposal, not a fresh one
    gate_reasons: Array  # int32 GateReason mask of the proposal received this sample
    freshness_s: Array  # age of the proposal whose schedule is used (or of the newest one seen)
    context_ok: Array  # bool
    binding_ok: Array  # bool
    recovery: Array  # bool: candidate from R, or the accepted proposal carries a recovery cue
    residual: Array  # epsilon_k of Eq. 6 for the interval ending now, with the wrench the port integrated it
    #                  with (F_{k-1}); 0 without a previous sample
    beta: Array  # tank scale beta_k
    tank_energy: Array  # E_k
    tank_charge: Array  # A_k(theta_pass, theta_{k-1})
    damping_credit: Array  # P_{D,k}
    storage_slack: Array  # P_D - [V_k(M_k,K_k) - V_k(M_{k-1},K_{k-1}) + E_k - E_{k-1}] >= 0 (Eq. 7)
    theta: Schedule  # theta_k, the applied schedule
    margin_min: Array  # min_i rho_{k,i}(theta_k; theta_{k-1}); the contract is >= 2 d_margin
    governor_mode: Array  # int32 GovernorMode h_k
    governor_events: Array  # int32 GovernorEvent mask
    velocity_scale: Array  # commanded velocity scale for the admittance port
    stage: Array  # int32 task stage after this sample
    binding: Array  # int32 committed binding after this sample
    target_offset: Array  # (3,) committed target correction after this sample
    dt_ok: Array  # bool: dt was valid (the margin holds for the real dt)
    terminated: Array  # bool


class AdmittanceResult(NamedTuple):
    """One integration of Eq. 1 over a sample with the applied schedule held."""

    position: Array  # (6,) x_{k+1}
    velocity: Array  # (6,) v_{k+1}
    residual: Array  # epsilon of Eq. 6 for this interval
