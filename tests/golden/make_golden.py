"""Golden vectors for the shield: fixed inputs and the JAX float64 outputs, checked by tests/test_golden.py.

For every function of the parity table (`tests/test_parity.py: CASES`, under each configuration it is
checked with) this draws `CASES_PER_FUNCTION` inputs from the parity tests' distributions with a fixed
seed, runs the `paco_jax` function on them (`jax.vmap`, float64 under `jax.enable_x64`), and stores the
inputs and every output leaf in `shield_golden.npz`; it also stores a 300-sample `lax.scan` sequence of
`shield_step` (inputs and traces). `tests/test_golden.py` then holds BOTH `paco_jax` and the numpy port
`hardware/` to those outputs, so a change on either side shows up as a diff against the file, not only as
a disagreement between the two.

Regenerate (from the repository root):

    .venv/bin/python tests/golden/make_golden.py

A regeneration redefines what the tests accept as correct. Make it only as a deliberate, reviewed change:
after an intended change of the shield's behaviour, in its own commit whose message says which outputs
changed and why, with tests/test_parity.py passing first. Never regenerate to make a failing golden test
pass without understanding the failure.
"""

from __future__ import annotations

import pathlib
import subprocess
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:  # run as a script: make `tests` importable
    sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

from tests import test_parity as parity  # noqa: E402

PATH = pathlib.Path(__file__).with_name("shield_golden.npz")
SEED = 20260  # golden vectors' own seed, distinct from the parity tests'
CASES_PER_FUNCTION = 64
CASES_PER_ABLATION = 16  # shield_step under each ablation switch (its default config gets the full 64)
SEQUENCE_KINDS = ("forces",)  # soft, impact, impulse-retreat and hard-stop events in one sequence
SEQUENCE_STEPS = 300  # the length draw_sequence is laid out for


def case_keys():
    """'name/config' for every (function, configuration) pair of the parity table."""
    return [f"{name}/{config}" for name, config in parity.case_ids()]


def split_key(key):
    name, config = key.split("/")
    return name, None if config == "None" else config


def draw_case(key, n):
    """The float64 arguments of one golden case, drawn with the golden seed."""
    name, config_name = split_key(key)
    rng = np.random.default_rng([SEED, parity.case_ids().index((name, config_name))])
    return parity.cast(parity.CASES[name].draw(rng, n, parity.CONFIGS[config_name or "default"]), np.float64)


def case_size(key):
    name, config_name = split_key(key)
    return CASES_PER_ABLATION if name == "shield_step" and config_name != "default" else CASES_PER_FUNCTION


def draw_sequence(kind):
    index = SEQUENCE_KINDS.index(kind)
    return parity.cast(parity.draw_sequence(np.random.default_rng([SEED, 100, index]), SEQUENCE_STEPS,
                                            parity.CONFIG, kind), np.float64)


def leaves(tree):
    return [np.asarray(leaf) for leaf in jax.tree.leaves(tree)]


def main():
    arrays = {}
    with jax.enable_x64(True):
        for key in case_keys():
            name, config_name = split_key(key)
            args = draw_case(key, case_size(key))
            outputs = jax.tree.map(np.asarray, parity.jax_batched(name, config_name)(*args))
            for i, leaf in enumerate(leaves(args)):
                arrays[f"{key}/in/{i:03d}"] = leaf
            for i, leaf in enumerate(leaves(outputs)):
                arrays[f"{key}/out/{i:03d}"] = leaf
        init = parity.shield_jax.shield_init(parity.CONFIG, np.float64)
        for kind in SEQUENCE_KINDS:
            sequence = draw_sequence(kind)
            _, traces = parity.run_sequence_jax(parity.CONFIG, init, sequence)
            for i, leaf in enumerate(leaves(sequence)):
                arrays[f"sequence/{kind}/in/{i:03d}"] = leaf
            for i, leaf in enumerate(leaves(traces)):
                arrays[f"sequence/{kind}/out/{i:03d}"] = leaf
    revision = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                              text=True).stdout.strip()
    arrays["meta"] = np.array([f"jax {jax.__version__}", f"numpy {np.__version__}", f"git {revision}",
                               "regenerate: .venv/bin/python tests/golden/make_golden.py, reviewed"])
    np.savez_compressed(PATH, **arrays)
    print(f"wrote {PATH.relative_to(ROOT)}: {len(arrays)} arrays, {PATH.stat().st_size / 1e3:.0f} kB")


if __name__ == "__main__":
    main()
