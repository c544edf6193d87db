"""Theorem 1 on very many adversarial samples: boxes, margin, tank, beta, Alg. 3, Eq. 7, finite schedule.

Independent samples (>= 10^5 per dtype, vmapped) and scanned sequences (1000+ samples carrying the tank),
in float32 and float64, from the adversarial distribution of `experiments/adversarial.py`, whose coverage
of the hostile input classes is checked here too, so the contract is never proved on tame data. Every
sample is checked by the independent auditor `paco_jax.audit` (as Table 1 (top) counts them:
`experiments.contract.audited_samples`); the states are drawn at random, so the port's residual and the
storage inequality are audited on real dynamics in tests/test_theorem1_dynamics.py.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.adversarial import sample_batch
from experiments.contract import audited_samples, scan_sequence
from paco_jax.audit import audit_sample
from paco_jax.config import CandidateKind, GateReason, GovernorMode, ShieldConfig
from paco_jax.shield import shield_step

CONFIG = ShieldConfig()
N_INDEPENDENT = 100_000


@pytest.fixture(params=["float32", "float64"])
def dtype(request):
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", request.param == "float64")
    yield jnp.dtype(request.param)
    jax.config.update("jax_enable_x64", previous)


@functools.lru_cache(maxsize=4)
def _independent(config, n, dtype, seed=2026):
    """Samples, outputs and checks (computed once per config/size/dtype for the tests that share them)."""
    @jax.jit
    def run(key):
        prev, inputs = sample_batch(config, key, n, dtype=dtype)
        new, trace = jax.vmap(lambda s, i: shield_step(config, s, i))(prev, inputs)
        check = audit_sample(config, audited_samples(config, prev, inputs, trace))
        return prev, inputs, new, trace, check
    return jax.device_get(run(jax.random.key(seed)))


def test_every_sample_of_1e5_adversarial_inputs_satisfies_theorem_1(dtype):
    prev, inputs, new, trace, check = _independent(CONFIG, N_INDEPENDENT, dtype)
    assert trace.theta.mass.dtype == dtype
    for name, flags in check._asdict().items():
        assert not flags.any(), f"{name}: {int(flags.sum())} of {N_INDEPENDENT} samples violate it"
    # Every applied schedule is finite, E stays in the tank, beta in [0, 1].
    assert np.isfinite(np.stack(trace.theta)).all()
    assert (new.tank_energy >= CONFIG.tank_min).all() and (new.tank_energy <= CONFIG.tank_max).all()
    assert ((trace.beta >= 0) & (trace.beta <= 1)).all()
    # Margin minimum recorded in the trace agrees, on samples with a valid dt.
    assert (trace.margin_min[trace.dt_ok] >= 2 * CONFIG.d_margin).all()
    # An invalid dt holds the previous schedule exactly.
    held = ~trace.dt_ok
    assert held.sum() > 0
    for applied, previous in zip(trace.theta, prev.theta):
        np.testing.assert_array_equal(applied[held], previous[held])


def test_adversarial_distribution_covers_every_hostile_input_class(dtype):
    prev, inputs, new, trace, _ = _independent(CONFIG, N_INDEPENDENT, dtype)
    p = inputs.proposal
    theta = np.stack(p.theta)  # (3, n, 6)
    dt = inputs.dt_s
    classes = {
        "NaN schedule entry": np.isnan(theta).any(axis=(0, 2)),
        "+inf schedule entry": np.isposinf(theta).any(axis=(0, 2)),
        "-inf schedule entry": np.isneginf(theta).any(axis=(0, 2)),
        "negative finite entry": (np.isfinite(theta) & (theta < 0)).any(axis=(0, 2)),
        "huge entry (>= 1e29)": (np.isfinite(theta) & (np.abs(theta) >= 1e29)).any(axis=(0, 2)),
        "mass jump the damping cannot back": p.present & (
            2 * np.clip(p.theta.damping, 5, 500) - (np.clip(p.theta.mass, 0.1, 10) - prev.theta.mass) / np.where(
                np.isfinite(dt) & (dt > 0), dt, CONFIG.dt_s)[:, None] < 2 * CONFIG.d_margin).any(axis=1),
        "zero dt": dt == 0, "negative dt": dt < 0, "huge dt": np.isfinite(dt) & (dt > 1e3),
        "NaN dt": np.isnan(dt), "inf dt": np.isinf(dt),
        "missing proposal": ~p.present,
        "stale proposal": (trace.gate_reasons & GateReason.STALE) != 0,
        "future or slow proposal": (trace.gate_reasons & GateReason.TIMING) != 0,
        "wrong context": (trace.gate_reasons & GateReason.CONTEXT) != 0,
        "bad binding": (trace.gate_reasons & GateReason.BINDING) != 0,
        "non-finite wrench": ~np.isfinite(inputs.wrench).all(axis=1),
        "non-finite state": ~np.isfinite(inputs.velocity).all(axis=1),
        "hard wrench (stop)": trace.governor_mode == GovernorMode.STOP,
        "tank nearly empty": prev.tank_energy < CONFIG.tank_min + 0.05,
        "tank limits beta < 1": trace.beta < 1,
        "proposal schedule used": trace.candidate == CandidateKind.FRESH,
        "latched proposal used": trace.candidate == CandidateKind.LATCHED,
    }
    for name, present in classes.items():
        assert present.sum() >= 100, f"the adversarial sample has only {int(present.sum())} cases of {name}"


def test_without_projection_the_same_samples_violate_the_margin(dtype):
    """The check can fail: the paper's No Proj. condition breaks the margin on these very samples."""
    _, _, _, _, check = _independent(ShieldConfig(enable_box=False, enable_margin=False), 20_000, dtype)
    assert check.margin.mean() > 0.05


def _sequences(config, sequences, steps, dtype, seed=7):
    @jax.jit
    def run(key):
        prev, inputs, new, trace = jax.vmap(lambda k: scan_sequence(config, k, steps, dtype))(
            jax.random.split(key, sequences))
        return prev, new, trace, audit_sample(config, audited_samples(config, prev, inputs, trace))
    return jax.device_get(run(jax.random.key(seed)))


def test_scanned_sequences_carrying_the_tank_keep_the_contract_and_eq7_by_the_independent_audit(dtype):
    sequences, steps = 32, 1200
    prev, new, trace, audited = _sequences(CONFIG, sequences, steps, dtype)
    assert audited.box.size == sequences * steps
    for name, flags in audited._asdict().items():
        assert not flags.any(), f"audit {name}: {int(flags.sum())} of {sequences * steps} sequence samples"
    # The tank invariant holds at every step of every sequence.
    assert (new.tank_energy >= CONFIG.tank_min).all() and (new.tank_energy <= CONFIG.tank_max).all()
    # The sequences really exercise the shield: the proposal is used often and the tank binds.
    assert (trace.candidate == CandidateKind.FRESH).mean() > 0.2
    assert (trace.beta < 1).sum() > 100
    assert not trace.terminated[:, -1].all()


@pytest.mark.slow
def test_theorem_1_holds_on_1e7_independent_samples():
    from experiments.contract import run_independent

    counts = run_independent(CONFIG, jax.random.key(11), 10_000_000, jnp.float32)
    assert counts["n"] == 10_000_000 and counts["used"] > 2_000_000
    assert counts["contract"] == 0, counts


@pytest.mark.gpu
def test_theorem_1_holds_on_1e8_samples_on_the_accelerator():
    if jax.default_backend() == "cpu":
        pytest.skip("no accelerator visible to JAX")
    from experiments.contract import run_independent

    counts = run_independent(CONFIG, jax.random.key(12), 100_000_000, jnp.float32)
    assert counts["n"] == 100_000_000 and counts["contract"] == 0, counts
