"""Both implementations (`paco_jax`, the numpy port in `hardware/`) against hand-derived golden vectors.

The expected values (`tests/golden/hand_derived.py`) come from the paper's formulas in exact rational
arithmetic, not from either implementation. Each float64 output must be within `RTOL` (64 eps) of the exact
value, relative, or `ATOL` of an exact zero; integer outputs (governor mode and events) must be equal.
Runtime: a few seconds.
"""

from __future__ import annotations

import functools
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hardware import admittance_np, energy_np, shield_np
from paco_jax import admittance as admittance_jax
from paco_jax import energy as energy_jax
from paco_jax import shield as shield_jax
from tests.golden import hand_derived as golden

CASES = golden.all_cases()
JAX = {"margin": energy_jax.margin, "project": shield_jax.project, "tank_update": shield_jax.tank_update,
       "governor_step": shield_jax.governor_step, "admittance_step": admittance_jax.admittance_step,
       "fixed_parameter_residual": energy_jax.fixed_parameter_residual}
NUMPY = {"margin": energy_np.margin, "project": shield_np.project, "tank_update": shield_np.tank_update,
         "governor_step": shield_np.governor_step, "admittance_step": admittance_np.admittance_step,
         "fixed_parameter_residual": energy_np.fixed_parameter_residual}


@pytest.fixture(autouse=True)
def x64():
    previous = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", previous)


def flat_outputs(result) -> dict:
    """Output leaf path (plus [i] for each entry of a vector) -> numpy scalar."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(result)[0]:
        leaf = np.asarray(leaf)
        key = jax.tree_util.keystr(path)
        if leaf.ndim == 0:
            out[key] = leaf[()]
        else:
            out.update({f"{key}[{i}]": value for i, value in enumerate(leaf.ravel())})
    return out


def call(implementation: str, case: golden.HandCase):
    functions = JAX if implementation == "jax" else NUMPY
    fn = functions[case.function]
    if case.config:
        fn = functools.partial(fn, golden.CONFIGS[case.config])
    if implementation == "jax":
        return jax.jit(fn)(*jax.tree.map(jnp.asarray, case.args))
    with np.errstate(all="ignore"):
        return fn(*case.args)


def check(case: golden.HandCase, outputs: dict, label: str):
    missing = set(case.expected) - set(outputs)
    assert not missing, f"{label}: no output {sorted(missing)}"
    for key, exact in case.expected.items():
        actual = outputs[key]
        if isinstance(exact, Fraction):
            assert np.asarray(actual).dtype == np.float64, f"{label}{key}: dtype {np.asarray(actual).dtype}"
            error = abs(Fraction(float(actual)) - exact)
            bound = Fraction(golden.RTOL) * abs(exact) + Fraction(golden.ATOL)
            assert error <= bound, (f"{label}{key}: {float(actual)!r}, exact {float(exact)!r} "
                                    f"({exact}), error {float(error):.3g} > {float(bound):.3g}")
        else:
            assert int(actual) == exact, f"{label}{key}: {actual}, derived {exact}"


@pytest.mark.parametrize("implementation", ["jax", "numpy"])
@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_implementation_matches_the_exact_derivation(case, implementation):
    check(case, flat_outputs(call(implementation, case)), f"{implementation} {case.name}: ")


def test_the_derivations_cover_each_function_and_their_sub_cases():
    functions = {case.function for case in CASES}
    assert functions == set(JAX) == set(NUMPY)
    assert sum(case.function == "governor_step" for case in CASES) >= 5
    by_name = {case.name: case for case in CASES}
    limited = by_name["tank_update: tank-limited: 0 < beta < 1, E_k = E_min"].expected
    assert 0 < limited[".beta"] < 1 and limited[".tank_energy"] == Fraction(golden.CONFIG.tank_min)
    assert by_name["tank_update: empty tank, no credit: beta = 0"].expected[".beta"] == 0
    project = by_name["project: six sub-cases at 250 Hz"].expected
    assert abs(project[".damping[1]"] - Fraction(29, 2)) < Fraction(1, 10**9)  # raised to 14.5, the jump kept
    assert project[".mass[1]"] == Fraction(1.1)
    assert project[".damping[2]"] == 500 and project[".mass[2]"] < 7  # the cut
    events = {case.expected[".events"] for case in CASES if case.function == "governor_step"}
    assert len(events) >= 6  # distinct event masks: safe, soft, hard, impact, impulse, stale
