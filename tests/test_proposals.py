"""The JAX proposal sources against the robot's numpy services, the policy-rate delivery against the
lockstep client, the unshielded runtime against the robot's energy-tank supervisor, and the registry."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.insertion import Command, Observation, Route
from hardware.loop import EnergyTankSupervisor
from hardware.sources import (LockstepClient, SourceObservation, energy_tank_init, energy_tank_service,
                              energy_tank_step, nonsemantic_service, paco_service)
from paco_jax.config import GovernorMode, ShieldConfig
from paco_jax.direct import direct_step
from paco_jax.shield import shield_init
from paco_jax.types import Proposal, Schedule, ShieldInput
from proposals import (SOURCES, TABLE1_CONTROLLERS, check_names, make_source, switch_source, switch_state)
from proposals.energy_tank import energy_tank_desired, energy_tank_update
from proposals.paco import nonsemantic_proposal, paco_proposal
from proposals.service import at_policy_rate

CONFIG = ShieldConfig()


def _random_observation(rng, ports=3):
    """A JAX Observation and the SourceObservation the robot loop would build for the same state."""
    stage = int(rng.integers(0, 3))
    binding = int(rng.integers(-1, ports))
    goal = bool(rng.integers(0, 2)) and binding >= 0
    target = int(rng.integers(0, ports))
    limit = float(rng.choice([8.0, 15.0, 25.0]))
    believed = rng.uniform(-0.05, 0.05, (ports, 3))
    tcp = rng.uniform(-0.05, 0.05, 3)
    wrench = rng.normal(0, 8, 6) * np.array([1, 1, 1, 0.05, 0.05, 0.05])
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    theta = Schedule(f32(np.ones(6)), f32(np.full(6, 50.0)), f32(np.full(6, 500.0)))
    obs = Observation(time_s=f32(1.0), wrench=f32(wrench), pose=f32(np.concatenate([tcp, np.zeros(3)])),
                      reference=f32(np.zeros(6)), stage=jnp.int32(stage), binding=jnp.int32(binding),
                      goal_reached=jnp.asarray(goal), depth_estimate=f32(0.0), governor_mode=jnp.int32(0),
                      tank_energy=f32(10.0), believed_ports=f32(believed), instruction_target=jnp.int32(target),
                      context_id=jnp.int32(0), port_position=f32(np.zeros(6)), port_velocity=f32(np.zeros(6)),
                      theta=theta, material=jnp.int32(0), material_force_limit_n=f32(limit), dt_s=f32(0.004))
    source_obs = SourceObservation(time_s=1.0, stage=stage, binding=binding, goal_reached=goal,
                                   instruction_target=target, context_id=0, material=0, material_force_limit_n=limit,
                                   believed_ports=believed, tcp_position=tcp, wrench=wrench, governor_mode=0)
    return obs, source_obs


def _assert_same(proposal: Proposal, reply: dict):
    assert int(proposal.binding) == reply["binding"]
    assert int(proposal.stage) == reply["stage"]
    assert bool(proposal.recovery_cue) == reply["recovery_cue"]
    for field in ("mass", "damping", "stiffness"):
        np.testing.assert_allclose(np.asarray(getattr(proposal.theta, field)), reply[field], rtol=1e-6)


@pytest.mark.parametrize("seed", range(40))
def test_paco_and_nonsemantic_propose_what_the_robot_services_propose(seed):
    obs, source_obs = _random_observation(np.random.default_rng(seed))
    _assert_same(jax.jit(paco_proposal)(obs), paco_service(source_obs))
    _assert_same(jax.jit(nonsemantic_proposal)(obs), nonsemantic_service(source_obs))


@pytest.mark.parametrize("seed", range(40))
def test_energy_tank_desired_schedule_and_tank_match_the_robot_controller(seed):
    rng = np.random.default_rng(seed)
    obs, source_obs = _random_observation(rng)
    desired = energy_tank_desired(obs.wrench, jnp.float32)
    reply = energy_tank_service(source_obs)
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
    client = LockstepClient(paco_service, source_id=10, context_id=0)
    expected = []
    for t in times:
        obs_np = SourceObservation(time_s=float(t), stage=0, binding=-1, goal_reached=False, instruction_target=0,
                                   context_id=0, material=0, material_force_limit_n=15.0,
                                   believed_ports=np.zeros((1, 3)), tcp_position=np.zeros(3), wrench=np.zeros(6),
                                   governor_mode=0)
        client.submit(obs_np)
        p = client.take(float(t))
        expected.append((bool(p.present), float(p.issued_s), float(p.received_s)))
    source = make_source("paco")
    obs, _ = _random_observation(np.random.default_rng(0), ports=1)
    state = source.init(_params_stub())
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


def _params_stub():
    from envs.scene import SceneConfig
    from envs.tasks import nominal_task
    return nominal_task(SceneConfig())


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
        source_obs = SourceObservation(time_s=t, stage=0, binding=0, goal_reached=False, instruction_target=0,
                                       context_id=0, material=0, material_force_limit_n=15.0,
                                       believed_ports=np.zeros((1, 3)), tcp_position=np.zeros(3), wrench=wrench,
                                       governor_mode=0)
        reply = energy_tank_service(source_obs)
        proposal_np = proposal_from_reply(reply, issued_s=t, received_s=t, source_id=12, context_id=0)
        out = supervisor.step(np_state, _np_inputs(proposal_np, wrench, position, velocity, t))
        np_state = out.state
        # JAX: the tank in the source, then the direct runtime.
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        update = energy_tank_update(CONFIG, jax_state.theta, tank, energy_tank_desired(f(wrench), jnp.float32),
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
    old = Proposal(present=jnp.asarray(True), binding=jnp.int32(0), stage=jnp.int32(1), recovery_cue=jnp.asarray(False),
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
    assert TABLE1_CONTROLLERS[-1] == "paco"
    with pytest.raises(ValueError, match="unknown source 'pid'"):
        check_names(["paco", "pid"])
    with pytest.raises(ValueError, match="must not repeat"):
        check_names(["paco", "paco"])
    with pytest.raises(ValueError, match="at least one"):
        check_names([])


def test_switch_source_returns_the_chosen_sources_command():
    obs, _ = _random_observation(np.random.default_rng(5), ports=1)
    params = _params_stub()
    switch = switch_source(["energy-tank", "nominal"])
    for index, route in ((0, Route.DIRECT), (1, Route.SHIELD)):
        state = switch_state(switch, params, index)
        command, _ = jax.jit(switch.propose)(obs, jax.random.key(1), state)
        assert isinstance(command, Command) and int(command.route) == route
    with pytest.raises(ValueError, match="period_s"):
        at_policy_rate(make_source("nominal"), period_s=0.0)
