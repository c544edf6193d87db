"""The JAX proposal sources against the robot's numpy services, the policy-rate delivery against the
lockstep client, the unshielded runtime against the robot's energy-tank supervisor, and the registry."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.interface import Command, Route
from hardware.loop import EnergyTankSupervisor
from hardware.sources import (LockstepClient, energy_tank_init, energy_tank_service, energy_tank_step,
                              nonsemantic_service, oracle_service)
from paco_jax.config import GovernorMode, ShieldConfig
from paco_jax.direct import direct_step
from paco_jax.observation import Observation, TaskTruth
from paco_jax.shield import shield_init
from paco_jax.types import Proposal, Schedule, ShieldInput
from proposals import SOURCES, TABLE1_CONTROLLERS, check_names, make_source, switch_source
from proposals.energy_tank import energy_tank_desired, energy_tank_update
from proposals.nonsemantic import nonsemantic_proposal
from proposals.oracle import oracle_proposal
from proposals.service import at_policy_rate
from proposals.vla.checkpoint import DEFAULT_CHECKPOINT

CONFIG = ShieldConfig()


def numpy_observation(time_s=1.0, stage=0, binding=-1, goal=False, target=0, limit=15.0, believed=None,
                      tcp=None, wrench=None, program_target=-1) -> Observation:
    """The observation the robot loop builds (numpy values, the oracle's truth attached)."""
    believed = np.zeros((1, 3)) if believed is None else np.asarray(believed, np.float64)
    tcp = np.zeros(3) if tcp is None else np.asarray(tcp, np.float64)
    wrench = np.zeros(6) if wrench is None else np.asarray(wrench, np.float64)
    truth = TaskTruth(target_port=np.int32(target), material=np.int32(0), force_limit_n=np.float64(limit),
                      port_positions=believed)
    theta = Schedule(np.ones(6), np.full(6, 50.0), np.full(6, 500.0))
    return Observation(time_s=np.float64(time_s), dt_s=np.float64(0.004), wrench=wrench, wrench_stamp_s=np.float64(time_s),
                       pose=np.concatenate([tcp, np.zeros(3)]), reference=np.zeros(6), port_position=np.zeros(6),
                       port_velocity=np.zeros(6), theta=theta, stage=np.int32(stage), binding=np.int32(binding),
                       goal_reached=bool(goal), depth_estimate=0.0, governor_mode=np.int32(0), tank_energy=10.0,
                       believed_ports=believed, port_present=np.ones(len(believed), bool),
                       program_target=np.int32(program_target), context_id=np.int32(0),
                       truth=truth)


def as_jax(observation: Observation) -> Observation:
    """The same observation as the simulator fills it (float32 and int32 JAX arrays)."""
    def convert(value):
        value = np.asarray(value)
        if value.dtype == np.float64:
            return jnp.asarray(value, jnp.float32)
        return jnp.asarray(value)
    return jax.tree.map(convert, observation)


def _random_observation(rng, ports=3):
    """A JAX Observation and the numpy one the robot loop would build for the same state."""
    stage = int(rng.integers(0, 3))
    binding = int(rng.integers(-1, ports))
    goal = bool(rng.integers(0, 2)) and binding >= 0
    source_obs = numpy_observation(stage=stage, binding=binding, goal=goal, target=int(rng.integers(0, ports)),
                                   limit=float(rng.choice([8.0, 15.0, 25.0])),
                                   believed=rng.uniform(-0.05, 0.05, (ports, 3)), tcp=rng.uniform(-0.05, 0.05, 3),
                                   wrench=rng.normal(0, 8, 6) * np.array([1, 1, 1, 0.05, 0.05, 0.05]),
                                   program_target=int(rng.integers(-1, ports)))
    return as_jax(source_obs), source_obs


def _assert_same(proposal: Proposal, reply: dict):
    assert int(proposal.binding) == reply["binding"]
    assert int(proposal.stage) == reply["stage"]
    assert bool(proposal.recovery_cue) == reply["recovery_cue"]
    for field in ("mass", "damping", "stiffness"):
        np.testing.assert_allclose(np.asarray(getattr(proposal.theta, field)), reply[field], rtol=1e-6)


@pytest.mark.parametrize("seed", range(40))
def test_oracle_and_nonsemantic_propose_what_the_robot_services_propose(seed):
    obs, source_obs = _random_observation(np.random.default_rng(seed))
    _assert_same(jax.jit(oracle_proposal)(obs), oracle_service(source_obs))
    _assert_same(jax.jit(nonsemantic_proposal)(obs), nonsemantic_service(source_obs))


def test_a_source_that_is_not_an_oracle_never_receives_the_truth():
    """The runner strips `Observation.truth` for non-privileged sources: reading it fails at trace time."""
    from envs.interface import ProposalSource, for_source

    obs, _ = _random_observation(np.random.default_rng(0))
    peeking = ProposalSource("peeking", lambda o, s: (), lambda o, key, state: (o.truth.target_port, state))
    with pytest.raises(AttributeError):
        jax.jit(peeking.propose)(for_source(peeking, obs), jax.random.key(0), ())
    assert for_source(make_source("oracle", CONFIG), obs).truth is not None
    for name in SOURCES:
        if name == "paco-vla" and not DEFAULT_CHECKPOINT.is_file():  # tests/test_vla_model.py builds it from a trained one
            with pytest.raises(FileNotFoundError, match="proposals.vla.train"):
                make_source(name, CONFIG)
            continue
        source = make_source(name, CONFIG)
        assert (for_source(source, obs).truth is not None) == (name in ("oracle", "nominal")), name


@pytest.mark.parametrize("seed", range(40))
def test_energy_tank_desired_schedule_and_tank_match_the_robot_controller(seed):
    rng = np.random.default_rng(seed)
    obs, source_obs = _random_observation(rng)
    desired = energy_tank_desired(CONFIG, obs.wrench, jnp.float32)
    reply = energy_tank_service(CONFIG)(source_obs)
    for field in ("mass", "damping", "stiffness"):
        np.testing.assert_allclose(np.asarray(getattr(desired, field)), reply[field], rtol=1e-5)
    # The tank on a random previous schedule, level and port state; some draws leave it short of funds.
    prev = Schedule(rng.uniform(0.1, 3, 6), rng.uniform(5, 300, 6), rng.uniform(0, 400, 6))
    position, velocity = rng.normal(0, 0.05, 6), rng.normal(0, 0.3, 6)
    level = float(rng.uniform(0.5, 3.0))
    state = energy_tank_init(CONFIG, prev)._replace(tank_energy=level)
    reference = energy_tank_step(CONFIG, state, Schedule(*(np.asarray(reply[f]) for f in ("mass", "damping", "stiffness"))),
                                 position, velocity, 0.004)
    update = energy_tank_update(CONFIG, Schedule(*(jnp.asarray(v, jnp.float32) for v in prev)), jnp.float32(level),
                                desired, jnp.asarray(position, jnp.float32), jnp.asarray(velocity, jnp.float32),
                                jnp.float32(0.004))
    np.testing.assert_allclose(float(update.fraction), reference.fraction, atol=2e-4)
    np.testing.assert_allclose(float(update.tank_energy), reference.state.tank_energy, rtol=1e-4, atol=1e-4)
    for field in ("mass", "damping", "stiffness"):
        np.testing.assert_allclose(np.asarray(getattr(update.theta, field)), getattr(reference.theta, field),
                                   rtol=2e-4, atol=1e-3)


def test_the_tank_refuses_a_stiffening_it_cannot_fund():
    """A 1 J tank cannot pay 1/2 dK x^2 = 4 J: only the affordable share of the change is applied."""
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    prev = Schedule(f(np.ones(6)), f(np.full(6, 50.0)), f(np.full(6, 100.0)))
    desired = prev._replace(stiffness=f(np.full(6, 900.0)))
    position = f([0.1, 0, 0, 0, 0, 0])  # 1/2 * 800 * 0.01 = 4 J of extra storage
    update = energy_tank_update(CONFIG, prev, f(1.0), desired, position, f(np.zeros(6)), f(0.004))
    assert float(update.tank_energy) == pytest.approx(CONFIG.tank_min, abs=1e-6)
    assert float(update.fraction) == pytest.approx((1.0 - CONFIG.tank_min) / 4.0, rel=1e-5)
    assert float(update.theta.stiffness[0]) == pytest.approx(100 + 800 * (0.5 / 4.0), rel=1e-5)
    funded = energy_tank_update(CONFIG, prev, f(10.0), desired, position, f(np.zeros(6)), f(0.004))
    assert float(funded.fraction) == 1.0 and float(funded.tank_energy) == pytest.approx(6.0, rel=1e-5)


def test_policy_rate_delivery_matches_the_lockstep_client():
    """Replies computed every 20 ms, delivered 10 ms later, missing in between: same samples, same stamps."""
    dt = 0.004
    times = np.arange(60) * dt
    client = LockstepClient(oracle_service, source_id=10, context_id=0)
    expected = []
    for t in times:
        client.submit(numpy_observation(time_s=float(t)))
        p = client.take(float(t))
        expected.append((bool(p.present), float(p.issued_s), float(p.received_s)))
    source = make_source("oracle", CONFIG)
    obs, _ = _random_observation(np.random.default_rng(0), ports=1)
    state = source.init(obs, None)
    step = jax.jit(source.propose)
    got = []
    for t in times:
        proposal, state = step(obs._replace(time_s=jnp.float32(t)), jax.random.key(0), state)
        got.append((bool(proposal.present), float(proposal.issued_s), float(proposal.received_s)))
    assert [g[0] for g in got] == [e[0] for e in expected]
    delivered = [(g, e) for g, e in zip(got, expected) if e[0]]
    assert len(delivered) >= 10
    for g, e in delivered:
        np.testing.assert_allclose(g[1:], e[1:], atol=1e-5)


def _np_inputs(proposal_np, wrench, position, velocity, t):
    return ShieldInput(proposal=proposal_np, wrench=np.asarray(wrench, float), wrench_stamp_s=np.float64(t),
                       position=np.asarray(position, float), velocity=np.asarray(velocity, float),
                       state_stamp_s=np.float64(t), time_s=np.float64(t), dt_s=np.float64(0.004),
                       context_id=np.int32(0), num_bindings=np.int32(1))


def test_direct_runtime_with_the_jax_tank_matches_the_robot_energy_tank_supervisor():
    """20 samples of contact building to a hard-force stop: schedule, tank, events, stop and velocity scale."""
    from hardware.sources import proposal_from_reply

    rng = np.random.default_rng(3)
    supervisor = EnergyTankSupervisor(CONFIG)
    np_state = supervisor.init()
    jax_state = shield_init(CONFIG, jnp.float32)
    tank = jnp.float32(CONFIG.tank_initial)
    step = jax.jit(lambda s, i, e: direct_step(CONFIG, s, i, e))
    for k in range(20):
        t = 0.004 * (k + 1)
        wrench = np.array([2.0 * k, 0.5 * k, 3.0, 0.01, 0.0, 0.0])  # lateral force passes 25 N at k = 13
        position, velocity = rng.normal(0, 0.002, 6), rng.normal(0, 0.02, 6)
        reply = energy_tank_service(CONFIG)(numpy_observation(time_s=t, binding=0, wrench=wrench, program_target=0))
        proposal_np = proposal_from_reply(reply, issued_s=t, received_s=t, source_id=12, context_id=0)
        out = supervisor.step(np_state, _np_inputs(proposal_np, wrench, position, velocity, t))
        np_state = out.state
        # JAX: the tank in the source, then the direct runtime.
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        update = energy_tank_update(CONFIG, jax_state.theta, tank, energy_tank_desired(CONFIG, f(wrench), jnp.float32),
                                    f(position), f(velocity), f(0.004))
        proposal = jax.tree.map(jnp.asarray, proposal_np)._replace(theta=update.theta, issued_s=f(t), received_s=f(t))
        inputs = ShieldInput(proposal=proposal, wrench=f(wrench), wrench_stamp_s=f(t), position=f(position),
                             velocity=f(velocity), state_stamp_s=f(t), time_s=f(t), dt_s=f(0.004),
                             context_id=jnp.int32(0), num_bindings=jnp.int32(1))
        jax_state, trace = step(jax_state, inputs, update.tank_energy)
        tank = jnp.where(trace.terminated, tank, update.tank_energy)
        assert bool(trace.terminated) == bool(out.trace.terminated), k
        assert int(trace.governor_mode) == int(out.trace.governor_mode), k
        assert int(trace.governor_events) == int(out.trace.governor_events), k
        assert float(trace.velocity_scale) == float(out.trace.velocity_scale), k
        for field in ("mass", "damping", "stiffness"):
            np.testing.assert_allclose(np.asarray(getattr(trace.theta, field)), getattr(out.trace.theta, field),
                                       rtol=3e-4, atol=1e-3, err_msg=f"{field} at sample {k}")
        if not bool(trace.terminated):
            np.testing.assert_allclose(float(trace.tank_energy), float(out.trace.tank_energy), rtol=1e-4, atol=1e-4)
    assert bool(trace.terminated), "the hard lateral force must stop both"


def test_direct_runtime_uses_a_stale_proposal_but_holds_on_a_stale_wrench_and_never_applies_nan():
    f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    state = shield_init(CONFIG, jnp.float32)
    theta = Schedule(f(np.ones(6)), f(np.full(6, 40.0)), f(np.full(6, 700.0)))
    old = Proposal(present=jnp.asarray(True), binding=jnp.int32(0), target_offset=f(np.zeros(3)), stage=jnp.int32(1),
                   recovery_cue=jnp.asarray(False),
                   theta=theta, issued_s=f(0.0), received_s=f(0.0), context_id=jnp.int32(7),
                   binding_valid=jnp.asarray(False), source_id=jnp.int32(20))
    inputs = ShieldInput(proposal=old, wrench=f(np.zeros(6)), wrench_stamp_s=f(5.0), position=f(np.zeros(6)),
                         velocity=f(np.zeros(6)), state_stamp_s=f(5.0), time_s=f(5.0), dt_s=f(0.004),
                         context_id=jnp.int32(0), num_bindings=jnp.int32(1))
    new_state, trace = direct_step(CONFIG, state, inputs)
    assert bool(trace.accepted) and float(trace.theta.stiffness[0]) == 700.0  # no gate: 5 s old, other context
    assert int(trace.stage) == 1 and float(trace.velocity_scale) == 1.0
    stale = inputs._replace(wrench_stamp_s=f(4.0))
    _, held = direct_step(CONFIG, new_state, stale)
    assert int(held.governor_mode) == GovernorMode.HOLD and float(held.velocity_scale) == 0.0
    nan = inputs._replace(proposal=old._replace(theta=theta._replace(stiffness=f(np.full(6, np.nan)))))
    _, kept = direct_step(CONFIG, new_state, nan)
    assert not bool(kept.accepted) and np.all(np.asarray(kept.theta.stiffness) == 700.0)
    huge = inputs._replace(proposal=old._replace(theta=theta._replace(stiffness=f(np.full(6, 1e6)))))
    _, clipped = direct_step(CONFIG, new_state, huge)
    assert np.all(np.asarray(clipped.theta.stiffness) == CONFIG.stiffness_max[0])  # actuator box


def test_registry_names_and_errors():
    assert set(TABLE1_CONTROLLERS) <= set(SOURCES)
    assert TABLE1_CONTROLLERS[-1] == "oracle"
    with pytest.raises(ValueError, match="unknown source 'pid'"):
        check_names(["oracle", "pid"])
    with pytest.raises(ValueError, match="must not repeat"):
        check_names(["oracle", "oracle"])
    with pytest.raises(TypeError, match="config must be a ShieldConfig"):
        make_source("oracle", None)
    with pytest.raises(ValueError, match="at least one"):
        check_names([])


def test_switch_source_returns_the_chosen_sources_command():
    obs, _ = _random_observation(np.random.default_rng(5), ports=1)
    switch = switch_source(["energy-tank", "nominal"], CONFIG)
    for index, route in ((0, Route.DIRECT), (1, Route.SHIELD)):
        state = switch.init(obs, index)
        command, _ = jax.jit(switch.propose)(obs, jax.random.key(1), state)
        assert isinstance(command, Command) and int(command.route) == route
    with pytest.raises(ValueError, match="period_s"):
        at_policy_rate(make_source("nominal", CONFIG), period_s=0.0)
