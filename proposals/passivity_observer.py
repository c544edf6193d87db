"""Time-domain passivity observer and controller (Hannaford and Ryu 2002) as a JAX source on the DIRECT route.

Owns `PassivitySchedules` / `PASSIVITY_SCHEDULES` (the wrapped variable-stiffness schedule), `ObserverState`,
`observer_init`, `observe_energy` (the observer), `passivity_damping` (the controller), `base_schedule` and
`passivity_observer` (the source).

The port. The environment integrates Eq. 1, M dv/dt + D v + K x = F, per axis over each sample with the
schedule theta_{n-1} held and the wrench F_{n-1} measured at the sample's start (backward Euler,
`paco_jax.admittance`: x_n = x_{n-1} + dt v_n). The power flowing into the port is F . v; its storage is
V = 1/2 v'Mv + 1/2 x'Kx. With theta held the port only dissipates (D v^2 and the integrator's own
1/2 M dv^2 + 1/2 K dx^2); a change of M or K at a nonzero state changes V at once, and an increase
(stiffening under load) is energy the controller made out of nothing.

Observer (PO). Per axis i, at sample n, from what the port did over the interval that ended now,

    W_i(n)     = W_i(n-1) + dt F_{n-1,i} v_{n,i}                (energy that flowed in; F_{n-1} as the port used it)
    V_i(n)     = 1/2 M_{n-1,i} v_{n,i}^2 + 1/2 K_{n-1,i} x_{n,i}^2   (storage at the schedule applied, obs.theta)
    E_obs,i(n) = W_i(n) - (V_i(n) - V_i(0))                     (energy the port has dissipated)

E_obs >= 0 is the port's passivity with storage V; E_obs < 0 means the port has given out more than it took
in and stored, i.e. the schedule generated energy. Each axis of the diagonal port is its own one-port (the
axes do not exchange energy), so each is observed on its own; the total is the sum.

Controller (PC). Where E_obs,i(n) < 0, a variable damper dissipates the excess over the next sample on top of
the base damping, with the H&R gain from the current velocity

    alpha_i(n) = -E_obs,i(n) / (dt max(v_{n,i}^2, v_floor,i^2)),   0 <= alpha_i <= D_max,i - D_base,i,

and alpha_i = 0 where E_obs,i >= 0. The floor guards |v| ~ 0 (a deficit with no motion asks for the most
damping the box allows); the bound is the damping box (the actuator limit). The damper's own dissipation is
part of what the port does next, so the observer books it without a separate term.

What a damper can do here. H&R's impedance-type PC acts on a port whose velocity the other side imposes, so
alpha v^2 dt repays the deficit in the same sample. This port is admittance-type (F in, v out) and the
schedule is the only handle, so the damper acts over the next interval and slows the very motion it needs:
a surplus stored in the spring is dissipated only as the spring releases it, at the box's damping on the
port's relaxation time D_max / K (E_obs is back at 0 after 66 samples, 0.26 s, when a 300 -> 1500 N/m jump
meets a released 2 mm offset; 21 samples without the damper), and where the environment keeps holding the
offset (friction, a face) no damping can repay it: the stiffened spring does the work on the holder and
E_obs stays negative until the hold lets go. In the rollouts the dips from the drive jump
last 6-15 samples (tests/test_classical_controllers.py).

Wrapped schedule (`PASSIVITY_SCHEDULES`), a stage-scheduled variable stiffness, ours, for an 8 mm square peg
(0.3-0.6 mm clearance, 0.4-0.8 mm chamfer) at 250 Hz in the box M in [0.1, 10], D in [5, 500], K in [0, 2000]:

* APPROACH, tracking: K = 1500 N/m, 30 N m/rad;
* ALIGN and the first `seat_depth_m` = 1 mm of INSERT, seating: compliant, K = 300 N/m on x, y, z and
  5 N m/rad, so the chamfer steers the peg (1 mm for 0.3 N);
* deeper in INSERT, driving: the axial stiffness jumps to K_z = 1500 N/m so the spring behind the connector
  pushes harder against the friction of the engaged length; laterally it stays at 300 N/m.
  This jump happens under axial load (the port is compressed by the friction it is pushing against), so it
  raises the storage by 1/2 (1500 - 300) x_z^2: the energy the observer must see and the controller dissipate.
* M = 1 kg / 0.1 kg m^2 throughout (no mass jumps: the margin of Eq. 3 is 2 D >= 10); base damping
  D = 150 N s/m (zeta = 4.3 at 300 N/m, 1.9 at 1500 N/m with M = 1 kg) and 5 N m s/rad (the floor).
* v_floor = 1 mm/s on the translations and 10 mrad/s on the rotations: below these the port moves less
  than 4 um (40 urad) per sample and the H&R gain is clipped to the box.

Proposals name the instruction's target, advance stages with `envs.nominal.next_stage` and are fresh every
sample; the source state carries the observer (`PassivityState.observer`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.interface import ProposalSource, Route, make_command, next_stage, proposal_from, workcell_target
from paco_jax.config import ShieldConfig
from paco_jax.constants import SOURCE_IDS, Stage
from paco_jax.observation import Observation
from paco_jax.types import Schedule
from proposals.fixed_admittance import validate_schedule


class PassivitySchedules(NamedTuple):
    approach: Schedule  # APPROACH: tracking
    seat: Schedule  # ALIGN, and INSERT above `seat_depth_m`
    drive: Schedule  # INSERT below `seat_depth_m`: the axial stiffness jumps up under load


_MASS = (1.0, 1.0, 1.0, 0.1, 0.1, 0.1)
_DAMPING = (150.0, 150.0, 150.0, 5.0, 5.0, 5.0)
PASSIVITY_SCHEDULES = PassivitySchedules(
    approach=Schedule(_MASS, _DAMPING, (1500.0, 1500.0, 1500.0, 30.0, 30.0, 30.0)),
    seat=Schedule(_MASS, _DAMPING, (300.0, 300.0, 300.0, 5.0, 5.0, 5.0)),
    drive=Schedule(_MASS, _DAMPING, (300.0, 300.0, 1500.0, 5.0, 5.0, 5.0)),
)
SEAT_DEPTH_M = 0.001
VELOCITY_FLOOR = (1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2)  # m/s, rad/s


class ObserverState(NamedTuple):
    """The passivity observer's memory, per axis (6,)."""

    work: jax.Array  # J: sum of dt F_{k-1} v_k since the start
    initial_storage: jax.Array  # J: V(0)
    prev_wrench: jax.Array  # the wrench the port integrates over the coming interval (F_{n-1} at the next update)
    started: jax.Array  # bool: V(0) has been taken
    energy: jax.Array  # J: E_obs(n), the last observation
    added_damping: jax.Array  # alpha(n), the controller's damper for the next sample


def observer_init(dtype=jnp.float32) -> ObserverState:
    zeros = jnp.zeros(6, dtype)
    return ObserverState(work=zeros, initial_storage=zeros, prev_wrench=zeros, started=jnp.asarray(False),
                         energy=zeros, added_damping=zeros)


def axis_storage(theta: Schedule, position, velocity):
    """V_i = 1/2 M_i v_i^2 + 1/2 K_i x_i^2, per axis."""
    return 0.5 * theta.mass * velocity**2 + 0.5 * theta.stiffness * position**2


def observe_energy(state: ObserverState, theta_applied: Schedule, position, velocity, wrench, dt_s) -> ObserverState:
    """One observer update (module docstring): book the interval that ended now, then remember `wrench`.

    `theta_applied`, `position`, `velocity` are theta_{n-1}, x_n, v_n; `wrench` is F_n, the force the port
    integrates over the next interval (a non-finite one is booked as zero: the port then holds still)."""
    storage = axis_storage(theta_applied, position, velocity)
    flow = jnp.where(state.started, dt_s * state.prev_wrench * velocity, 0)
    work = state.work + flow
    initial = jnp.where(state.started, state.initial_storage, storage)
    energy = work - (storage - initial)
    force = jnp.where(jnp.all(jnp.isfinite(wrench)), wrench, 0)
    return state._replace(work=work, initial_storage=initial, prev_wrench=force, started=jnp.asarray(True),
                          energy=energy)


def passivity_damping(energy, velocity, dt_s, headroom, velocity_floor):
    """alpha = -E_obs / (dt max(v^2, v_floor^2)) where E_obs < 0, clipped to [0, headroom]; 0 elsewhere."""
    speed_squared = jnp.maximum(velocity**2, velocity_floor**2)
    alpha = jnp.clip(-energy / (dt_s * speed_squared), 0, headroom)
    return jnp.where(energy < 0, alpha, 0)


def base_schedule(schedules: PassivitySchedules, stage, depth_estimate, seat_depth_m) -> Schedule:
    """The wrapped stage schedule: APPROACH tracks, ALIGN and shallow INSERT seat, deep INSERT drives."""
    drive = (stage >= Stage.INSERT) & (depth_estimate > seat_depth_m)
    approach = stage <= Stage.APPROACH
    return jax.tree.map(lambda a, s, d: jnp.where(approach, a, jnp.where(drive, d, s)),
                        schedules.approach, schedules.seat, schedules.drive)


class PassivityState(NamedTuple):
    schedules: PassivitySchedules
    seat_depth_m: jax.Array
    velocity_floor: jax.Array  # (6,)
    damping_max: jax.Array  # (6,) the box's top damping
    observer: ObserverState


def passivity_observer(schedules: PassivitySchedules = PASSIVITY_SCHEDULES, *, seat_depth_m: float = SEAT_DEPTH_M,
                       velocity_floor=VELOCITY_FLOOR, controller: bool = True, config: ShieldConfig,
                       name: str = "passivity-observer") -> ProposalSource:
    """The stage schedule wrapped by the time-domain passivity observer and controller (module docstring).

    `controller=False` keeps the observer and drops the controller (the bare stage schedule, observed): the
    ablation that shows what the variable damper changes."""
    checked = PassivitySchedules(*(validate_schedule(theta, f"schedules.{field}", config)
                                   for field, theta in zip(PassivitySchedules._fields, schedules)))
    if not (isinstance(seat_depth_m, (int, float)) and math.isfinite(seat_depth_m) and seat_depth_m >= 0):
        raise ValueError(f"seat_depth_m must be a finite depth >= 0 m, got {seat_depth_m!r}")
    floor = tuple(float(v) for v in velocity_floor)
    if len(floor) != 6 or not all(math.isfinite(v) and v > 0 for v in floor):
        raise ValueError(f"velocity_floor must be 6 finite speeds > 0, got {velocity_floor!r}")

    def init(obs: Observation, settings):
        dtype = obs.time_s.dtype
        arrays = PassivitySchedules(*(Schedule(*(jnp.asarray(v, dtype) for v in theta)) for theta in checked))
        return PassivityState(schedules=arrays, seat_depth_m=jnp.asarray(seat_depth_m, dtype),
                              velocity_floor=jnp.asarray(floor, dtype),
                              damping_max=jnp.asarray(config.damping_max, dtype), observer=observer_init(dtype))

    def propose(obs: Observation, key, state: PassivityState):
        observer = observe_energy(state.observer, obs.theta, obs.port_position, obs.port_velocity, obs.wrench,
                                  obs.dt_s)
        stage = next_stage(obs)
        base = base_schedule(state.schedules, stage, obs.depth_estimate, state.seat_depth_m)
        alpha = passivity_damping(observer.energy, obs.port_velocity, obs.dt_s, state.damping_max - base.damping,
                                  state.velocity_floor)
        alpha = alpha if controller else jnp.zeros_like(alpha)
        theta = base._replace(damping=base.damping + alpha)
        proposal = proposal_from(obs, theta, stage, workcell_target(obs), SOURCE_IDS["passivity-observer"])
        return make_command(proposal, route=Route.DIRECT), state._replace(
            observer=observer._replace(added_damping=alpha))

    return ProposalSource(name=name, init=init, propose=propose)
