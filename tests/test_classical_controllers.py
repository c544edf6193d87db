"""The classical baselines (fixed and rule admittance, passivity observer, force scheduling) on real rollouts.

One compiled batch runs all four sources (a local switch over the source objects, per instance) on the
paper's default shield config and the DIRECT route, and records each sample's env record, port state and
source state. Each controller has a test of the behaviour that defines it:

- fixed admittance applies one schedule on every sample;
- rule admittance applies its tracking schedule until the first sample whose measured |F| passes the contact
  threshold and its contact schedule from that sample on (and never switches on an instance without contact);
- the passivity observer books exactly the energy the port dissipates (unit tests against
  `paco_jax.admittance_step`), sees a planted stiffness jump as a negative E_obs, answers with damping and
  recovers; in the rollouts its E_obs equals the formula evaluated on the env's own port, and never stays
  negative;
- force scheduling, landing on the face beside a hole it cannot find, holds the measured axial contact
  force at its setpoint while the reference stays put on the force axis.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.insertion import EnvConfig, Failure, InsertionEnv
from envs.interface import Route, as_command
from envs.scene import MATERIAL_NAMES
from envs.tasks import nominal_task, sample_tasks
from paco_jax.admittance import admittance_step
from tests.builders import offline_audit
from paco_jax.config import ShieldConfig
from paco_jax.constants import SOURCE_IDS, Stage
from paco_jax.types import Schedule
from proposals.fixed_admittance import FIXED_SCHEDULE, fixed_admittance
from proposals.force_scheduling import FORCE_GAINS, force_scheduling
from proposals.passivity_observer import (PASSIVITY_SCHEDULES, observe_energy, observer_init, passivity_damping,
                                          passivity_observer)
from proposals.rule_admittance import CONTACT_ON_N, RULE_SCHEDULES, rule_admittance

NUM_STEPS = 300  # 1.2 s: every instance below inserts (or settles on the face) by then
FIXED, RULE, OBSERVER, FORCE = range(4)
DT = 0.004


def _switch(sources):
    """One source over `sources`, chosen per instance by an index (every source runs; one is used)."""

    def init(obs):
        return tuple(source.init(obs, None) for source in sources)

    def propose(obs, key, states, index):
        outs, states = zip(*(source.propose(obs, key, state) for source, state in zip(sources, states)))
        chosen = jax.tree.map(lambda *xs: jnp.stack(xs)[index], *(as_command(out) for out in outs))
        return chosen, tuple(states)

    return init, propose


@pytest.fixture(scope="module")
def batch():
    env = InsertionEnv(EnvConfig())
    scene = env.config.scene
    easy = sample_tasks(jax.random.key(1), 4, scene, "easy")
    medium = sample_tasks(jax.random.key(2), 4, scene, "medium")
    pick = lambda tasks, i: jax.tree.map(lambda a: a[i], tasks)
    face = nominal_task(scene, belief_error_m=(0.0025, 0.0, 0.0))  # 2.5 mm off: past any chamfer's capture range
    grippy = nominal_task(scene, material=MATERIAL_NAMES.index("soft_rubber"), clearance_m=0.0003)  # soft rubber, tight: axial friction at the jump
    cases = [(FIXED, pick(easy, 1)), (FIXED, pick(medium, 2)),
             (RULE, pick(easy, 0)), (RULE, pick(medium, 0)),
             (OBSERVER, grippy), (OBSERVER, pick(medium, 0)), (OBSERVER, pick(medium, 1)),
             (FORCE, face), (FORCE, pick(easy, 2))]
    index = jnp.asarray([c for c, _ in cases], jnp.int32)
    params = jax.tree.map(lambda *xs: jnp.stack(xs), *(p for _, p in cases))
    config = env.config.shield
    init, propose = _switch((fixed_admittance(config=config), rule_admittance(config=config),
                             passivity_observer(config=config), force_scheduling(config=config)))

    def rollout(p, key, which):
        reset_key, source_key = jax.random.split(key)
        state = env.reset(p, reset_key)

        def body(carry, sample_key):
            state, source_states = carry
            command, source_states = propose(env.observe(state), sample_key, source_states, which)
            state = env.step(state, command)
            return (state, source_states), (state.last, state.port_position, state.port_velocity, source_states,
                                            command)

        (state, _), samples = jax.lax.scan(body, (state, init(env.observe(state))), jax.random.split(source_key, NUM_STEPS))
        return samples, env.outcome(state)

    run = jax.jit(jax.vmap(rollout))
    (records, x, v, states, commands), outcome = jax.device_get(run(params, jax.random.split(jax.random.key(3), len(cases)),
                                                                    index))
    return {"env": env, "index": np.asarray(index), "records": records, "x": x, "v": v, "states": states,
            "commands": commands, "outcome": outcome}


def _rows(batch, controller):
    return np.flatnonzero(batch["index"] == controller)


def _end(batch, row):
    """Samples up to and including the one that ended the trial (the env freezes after it)."""
    done = batch["records"].done[row]
    return int(np.argmax(done)) + 1 if done.any() else len(done)


def _theta(batch, row, end):
    theta = batch["records"].shield.theta
    return np.stack([theta.mass[row, :end], theta.damping[row, :end], theta.stiffness[row, :end]], axis=1)


def _as_array(schedule: Schedule):
    return np.asarray([schedule.mass, schedule.damping, schedule.stiffness], np.float32)


# ------------------------------------------------------------------------------------------- all four

def test_every_source_sends_direct_fresh_commands_for_the_instructed_port(batch):
    commands, index = batch["commands"], batch["index"]
    ids = {FIXED: SOURCE_IDS["fixed-admittance"], RULE: SOURCE_IDS["rule-admittance"],
           OBSERVER: SOURCE_IDS["passivity-observer"], FORCE: SOURCE_IDS["force-scheduling"]}
    assert (commands.route == Route.DIRECT).all()
    assert np.isnan(commands.tank_energy).all()  # none of them keeps an energy tank
    for row, controller in enumerate(index):
        assert (commands.proposal.source_id[row] == ids[controller]).all()
    assert (batch["records"].shield.binding == 0).all()  # the instruction's (only) port, bound from the first sample
    assert (batch["outcome"].passivity_violations == 0).all()  # no mass jumps, schedules inside the box


def test_every_source_inserts_its_easy_and_medium_instances(batch):
    outcome = batch["outcome"]
    inserting = [row for row in range(len(batch["index"])) if row != _rows(batch, FORCE)[0]]
    assert outcome.success[inserting].all(), [Failure(int(f)).name for f in outcome.failure[inserting]]
    assert (outcome.hard_events == 0).all() and outcome.safety_success[inserting].all()


# --------------------------------------------------------------------------------------------- fixed

def test_the_environments_own_traces_audited_offline_give_its_in_loop_viol_and_contract_counts(batch):
    """Theorem 1 on the MJX environment's own traces: every sample rebuilt from the rollout's records and
    audited by `paco_jax.audit` gives, trial by trial, the counts the environment booked in the loop (here
    none: constant masses, schedules clipped into the box, the passivity observer's switches paid within
    these 1.2 s, a backward-Euler port). The same offline audit flags a trace corrupted in one sample: a mass
    jump its damping cannot back (margin, Viol.) and an interval the port did not integrate (residual)."""
    records, outcome = batch["records"], batch["outcome"]
    audited = offline_audit(batch["env"], records, direct=True)
    np.testing.assert_array_equal(audited.viol.sum(axis=1), outcome.passivity_violations)
    np.testing.assert_array_equal(audited.contract.sum(axis=1), outcome.contract_violations)
    assert not audited.contract.any() and audited.box.shape == records.done.shape
    row, k = _rows(batch, OBSERVER)[0], 100
    assert k < _end(batch, row)
    shield = records.shield
    mass = shield.theta.mass.copy()
    mass[row, k] += 2 * DT * shield.theta.damping[row, k] + 0.5
    jumped = offline_audit(batch["env"], records._replace(shield=shield._replace(theta=shield.theta._replace(
        mass=mass))), direct=True)
    assert np.argwhere(jumped.margin).tolist() == [[row, k]] and jumped.viol[row, k]
    force = records.port_force.copy()
    moving = np.abs(records.port_velocity[row, k + 1]) > 1e-6
    assert moving.any()
    force[row, k] -= 50.0 * np.sign(records.port_velocity[row, k + 1])  # against the motion it then had
    pushed = offline_audit(batch["env"], records._replace(port_force=force), direct=True)
    assert np.argwhere(pushed.residual).tolist() == [[row, k + 1]] and not pushed.viol.any()


def test_fixed_admittance_applies_one_schedule_on_every_sample(batch):
    expected = _as_array(FIXED_SCHEDULE)
    for row in _rows(batch, FIXED):
        end = _end(batch, row)
        stages = batch["records"].shield.stage[row, :end]
        assert set(stages.tolist()) == {Stage.APPROACH, Stage.ALIGN, Stage.INSERT}  # the whole task ...
        np.testing.assert_array_equal(_theta(batch, row, end), np.broadcast_to(expected, (end, 3, 6)))  # ... one theta


# ---------------------------------------------------------------------------------------------- rule

def test_rule_admittance_switches_to_its_contact_schedule_at_contact_and_not_before(batch):
    records, states = batch["records"], batch["states"][RULE]
    track, guarded, insert = (_as_array(theta) for theta in RULE_SCHEDULES)
    switched = 0
    for row in _rows(batch, RULE):
        end = _end(batch, row)
        seen_force = np.linalg.norm(records.wrench[row, :end, :3], axis=1)  # what the source saw at each sample
        over = np.flatnonzero(seen_force > CONTACT_ON_N)
        first = int(over[0]) if over.size else end
        theta, stage = _theta(batch, row, end), records.shield.stage[row, :end]
        np.testing.assert_array_equal(theta[:first], np.broadcast_to(track, (first, 3, 6)))
        assert not states.contact[row, :first].any() and states.contact[row, first:end].all()  # latched
        for k in range(first, end):
            np.testing.assert_array_equal(theta[k], insert if stage[k] >= Stage.INSERT else guarded)
        switched += first < end
    assert switched == 1  # the medium instance touches the chamfer; the easy one slides in untouched


# --------------------------------------------------------------------------------- passivity observer

def _observer_step(state, theta, x, v, force, dt=DT):
    return observe_energy(state, theta, jnp.asarray(x, jnp.float32), jnp.asarray(v, jnp.float32),
                          jnp.asarray(force, jnp.float32), dt)


def _schedule(mass, damping, stiffness):
    return Schedule(*(jnp.full(6, value, jnp.float32) for value in (mass, damping, stiffness)))


def test_observer_books_exactly_what_the_port_dissipates_when_the_schedule_is_held():
    """With theta held, E_obs(n) = sum of the backward-Euler port's dissipation dt D v^2 + 1/2 M dv^2 + 1/2 K dx^2
    (so E_obs >= 0): the observer's signs agree with how `admittance_step` integrates Eq. 1."""
    theta = Schedule(jnp.asarray([1, 2, 1, .1, .1, .5], jnp.float32), jnp.asarray([150, 20, 5, 5, 50, 5], jnp.float32),
                     jnp.asarray([300, 0, 2000, 5, 40, 0], jnp.float32))
    forces = jax.random.normal(jax.random.key(0), (120, 6)) * jnp.asarray([2, 2, 5, .1, .1, .1])
    state, x, v = observer_init(), jnp.zeros(6), jnp.zeros(6)
    state = observe_energy(state, theta, x, v, forces[0], DT)
    dissipated = jnp.zeros(6)
    for n in range(120):
        port = admittance_step(theta, x, v, forces[n], DT)
        dissipated += (DT * theta.damping * port.velocity**2 + 0.5 * theta.mass * (port.velocity - v)**2
                       + 0.5 * theta.stiffness * (port.position - x)**2)
        x, v = port.position, port.velocity
        state = observe_energy(state, theta, x, v, forces[min(n + 1, 119)], DT)
        np.testing.assert_allclose(state.energy, dissipated, rtol=2e-3, atol=1e-9)
    assert (state.energy > 0).all()


def test_passivity_controller_gain_is_hannaford_ryu_bounded_by_the_box_and_guarded_at_rest():
    energy = jnp.asarray([-1e-3, -1e-3, -1e-3, 1e-3, 0.0, -1e-9])
    velocity = jnp.asarray([0.1, 0.01, 0.0, 0.1, 0.1, 1.0])
    alpha = passivity_damping(energy, velocity, DT, jnp.full(6, 350.0), jnp.full(6, 1e-3))
    np.testing.assert_allclose(alpha, [1e-3 / (DT * 0.01), 350.0, 350.0, 0.0, 0.0, 1e-9 / DT], rtol=1e-5)
    assert np.isfinite(alpha).all()


def test_a_stiffness_jump_under_a_held_offset_is_seen_negative_damped_and_recovered():
    """The planted surplus: the port rests at x0 = F0 / K0 under a held force F0 (E_obs = 0), its stiffness jumps
    to K1 = 5 K0 (storage +1/2 (K1 - K0) x0^2 at once) as the hold lets go (a chamfer edge slipping). E_obs drops
    by that surplus, the controller raises damping to the box while E_obs < 0 and drops it once the port has
    dissipated the surplus (in the time the damped spring takes to release it, about 0.27 s here), and E_obs
    stays >= 0 after; in the end the port has dissipated all it stored.

    (Were the force still held, no damper could repay it: the stiffened spring then does work on the holder,
    and E_obs settles at -1/2 x0^2 (K1 - K0) K0 / K1 < 0 whatever the damping.)"""
    base_damping, k0, k1, force = 150.0, 300.0, 1500.0, 0.6
    x0 = force / k0
    x, v = jnp.zeros(6).at[0].set(x0), jnp.zeros(6)
    state = _observer_step(observer_init(), _schedule(1, base_damping, k0), x, v, jnp.zeros(6))  # V(0), released
    assert float(state.energy[0]) == 0
    damping = jnp.full(6, base_damping)
    history = []
    for _ in range(200):
        theta = _schedule(1, 0, k1)._replace(damping=damping)
        port = admittance_step(theta, x, v, jnp.zeros(6), DT)
        x, v = port.position, port.velocity
        state = _observer_step(state, theta, x, v, jnp.zeros(6))
        alpha = passivity_damping(state.energy, v, DT, 500.0 - base_damping, jnp.full(6, 1e-3))
        damping = base_damping + alpha
        history.append((float(state.energy[0]), float(alpha[0])))
    energy, alpha = np.asarray(history).T
    surplus = 0.5 * (k1 - k0) * x0**2
    assert energy[0] == pytest.approx(-surplus, rel=0.05)  # seen at the first sample after the jump
    assert alpha[0] == pytest.approx(500.0 - base_damping)  # damping to the box's top
    negative = np.flatnonzero(energy < 0)
    recovered = int(negative[-1]) + 1
    # A damper can only dissipate the surplus as the spring releases it: at the box's top damping the port relaxes
    # as x0 exp(-t K1 / D_max), and E_obs is back at 0 once the storage is down to 1/2 K0 x0^2.
    relaxation_samples = (500.0 / k1) * np.log(np.sqrt(k1 / k0)) / DT
    assert recovered <= 1.1 * relaxation_samples, (recovered, relaxation_samples)
    assert (alpha[:recovered] > 0).all() and (alpha[recovered:] == 0).all()
    assert (energy[recovered:] >= 0).all()
    assert energy[-1] == pytest.approx(0.5 * k0 * x0**2, rel=0.02)  # everything stored at the jump, dissipated


def test_observer_in_the_rollouts_is_the_formula_on_the_env_port_and_never_stays_negative(batch):
    records, states = batch["records"], batch["states"][OBSERVER]
    base_damping = np.asarray(PASSIVITY_SCHEDULES.seat.damping, np.float32)
    for row in _rows(batch, OBSERVER):
        end = _end(batch, row)
        x, v = batch["x"][row, :end], batch["v"][row, :end]  # x_{n+1}, v_{n+1} after sample n
        force = records.wrench[row, :end]  # the wrench the port integrated over sample n
        theta = records.shield.theta
        mass, stiffness = theta.mass[row, :end], theta.stiffness[row, :end]
        work = np.cumsum(DT * force.astype(np.float64) * v, axis=0)
        storage = 0.5 * mass * v.astype(np.float64) ** 2 + 0.5 * stiffness * x.astype(np.float64) ** 2
        expected = work - storage  # V(0) = 0 at the settled start
        observed = states.observer.energy[row, 1:end]  # booked at the sample after
        np.testing.assert_allclose(observed, expected[:end - 1], atol=2e-6, rtol=1e-3)
        # Where E_obs < 0 the next applied damping is above the stage's base, elsewhere it is the base.
        negative = observed < 0
        applied = theta.damping[row, 1:end]
        assert (applied[negative] > base_damping[None].repeat(end - 1, 0)[negative]).all()
        np.testing.assert_array_equal(applied[~negative], base_damping[None].repeat(end - 1, 0)[~negative])
        # Never stays negative: every dip ends within 0.1 s, and the trial ends with E_obs >= 0 on every axis.
        for axis in range(6):
            run = longest = 0
            for value in negative[:, axis]:
                run = run + 1 if value else 0
                longest = max(longest, run)
            assert longest <= 25, (row, axis, longest)
        assert (observed[-1] >= -1e-7).all()
    dipped = states.observer.added_damping[_rows(batch, OBSERVER)].max()
    assert dipped > 0  # the drive schedule's stiffness jump under friction generated energy the controller answered


# ---------------------------------------------------------------------------------------- force scheduling

def test_force_scheduling_holds_its_axial_force_on_the_face_beside_the_hole(batch):
    records, commands = batch["records"], batch["commands"]
    row = _rows(batch, FORCE)[0]
    assert not batch["outcome"].success[row] and batch["outcome"].depth[row] < 0.0002  # resting on the face
    stage = records.shield.stage[row]
    under_force = commands.force_axes[row, :, 2]
    np.testing.assert_array_equal(under_force, stage >= Stage.INSERT)  # selection: z from INSERT on
    assert not commands.force_axes[row][:, [0, 1, 3, 4, 5]].any()  # lateral axes and tilts: position control
    start = int(np.argmax(under_force))
    reference_z = records.reference[row, start:, 2]
    assert np.ptp(reference_z) == 0  # the reference does not move on the force axis
    assert (commands.proposal.theta.stiffness[row, start:, 2] == 0).all()
    last = slice(NUM_STEPS - 50, NUM_STEPS)  # the last 0.2 s
    setpoint = commands.force_setpoint[row, last, 2]
    np.testing.assert_allclose(setpoint, FORCE_GAINS.insert_force_n)
    axial = records.wrench[row, last, 2]  # measured contact force on the connector, +z: the face pushes back
    assert abs(axial.mean() - FORCE_GAINS.insert_force_n) < 0.05 * FORCE_GAINS.insert_force_n
    assert axial.std() < 0.1
    lateral_offset = np.abs(batch["x"][row, last, :2])
    assert lateral_offset.max() < 0.5e-3  # position-controlled axes stay on the reference (x = F / 2000 N/m)


# ------------------------------------------------------------------------------------------- validation

@pytest.mark.parametrize("make, message", [
    (lambda: fixed_admittance(FIXED_SCHEDULE._replace(stiffness=(500.0, 500.0, 2500.0, 10.0, 10.0, 10.0)), config=ShieldConfig()),
     r"theta.stiffness\[2\] must be in the parameter box \[0.0, 2000.0\]"),
    (lambda: fixed_admittance(FIXED_SCHEDULE._replace(mass=(1.0,) * 5), config=ShieldConfig()), "theta.mass must have 6 values"),
    (lambda: rule_admittance(config=ShieldConfig(), contact_on_n=0.0), "contact_on_n must be a finite force > 0 N"),
    (lambda: rule_admittance(RULE_SCHEDULES._replace(insert=FIXED_SCHEDULE._replace(damping=(1.0,) * 6)), config=ShieldConfig()),
     r"schedules.insert.damping\[0\] must be in the parameter box \[5.0, 500.0\]"),
    (lambda: passivity_observer(velocity_floor=(0.0,) * 6, config=ShieldConfig()), "velocity_floor must be 6 finite speeds > 0"),
    (lambda: force_scheduling(FORCE_GAINS._replace(force_axis_damping=600.0), config=ShieldConfig()), "gains.force_axis_damping"),
    (lambda: force_scheduling(FORCE_GAINS._replace(ramp_s=float("nan")), config=ShieldConfig()), "gains.ramp_s"),
])
def test_bad_gains_are_refused_naming_the_field_and_the_limit(make, message):
    with pytest.raises(ValueError, match=message):
        make()
