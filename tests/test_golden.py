"""Golden vectors: `paco_jax` and the numpy port `hardware/` against stored JAX float64 outputs.

`tests/golden/shield_golden.npz` holds fixed inputs and the outputs `paco_jax` gave when the file was made
(`tests/golden/make_golden.py`, which also says when and how it may be regenerated). Both implementations
must still give those outputs, field by field, to 1e-9 relative (with the parity tests' float64 floors):
a change on either side is caught even if the other side changed with it.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from hardware import shield_np
from tests import test_parity as parity
from tests.golden import make_golden as golden

GOLDEN = np.load(golden.PATH)
FLOAT64 = np.dtype(np.float64)


def stored(prefix, template):
    """The stored leaves under `prefix`, in the tree structure of `template`."""
    treedef = jax.tree.structure(template)
    count = treedef.num_leaves
    assert f"{prefix}/{count - 1:03d}" in GOLDEN and f"{prefix}/{count:03d}" not in GOLDEN, prefix
    return jax.tree.unflatten(treedef, [GOLDEN[f"{prefix}/{i:03d}"] for i in range(count)])


def golden_case(key):
    """(args, expected outputs) of one stored case."""
    name, config_name = golden.split_key(key)
    args = stored(f"{key}/in", golden.draw_case(key, 2))
    with jax.enable_x64(True):
        template = parity.jax_batched(name, config_name)(*args)
    return args, stored(f"{key}/out", template)


@pytest.fixture(autouse=True)
def x64():
    with jax.enable_x64(True):
        yield


def test_golden_file_is_complete_and_small():
    keys = {k.rsplit("/", 2)[0] for k in GOLDEN.files if k != "meta"}
    assert keys == set(golden.case_keys()) | {f"sequence/{kind}" for kind in golden.SEQUENCE_KINDS}
    assert golden.PATH.stat().st_size < 1_000_000


@pytest.mark.parametrize("key", golden.case_keys())
def test_jax_matches_golden(key):
    name, config_name = golden.split_key(key)
    args, expected = golden_case(key)
    actual = jax.tree.map(np.asarray, parity.jax_batched(name, config_name)(*args))
    parity.assert_fields_match(actual, expected, FLOAT64, f"jax {key}")


@pytest.mark.parametrize("key", golden.case_keys())
def test_numpy_port_matches_golden(key):
    name, config_name = golden.split_key(key)
    args, expected = golden_case(key)
    with np.errstate(all="ignore"):
        actual = parity.numpy_batched(name, config_name)(*args)
    parity.assert_fields_match(actual, expected, FLOAT64, f"numpy {key}")


@pytest.mark.parametrize("kind", golden.SEQUENCE_KINDS)
def test_sequences_match_golden(kind):
    """A stored lax.scan of shield_step: the scan and the numpy loop both give the stored traces."""
    sequence = stored(f"sequence/{kind}/in", golden.draw_sequence(kind))
    init = parity.shield_jax.shield_init(parity.CONFIG, np.float64)
    _, scanned = jax.tree.map(np.asarray, jax.jit(parity.run_sequence_jax, static_argnums=0)(
        parity.CONFIG, init, sequence))
    expected = stored(f"sequence/{kind}/out", scanned)
    parity.assert_fields_match(scanned, expected, FLOAT64, f"jax sequence[{kind}]")
    _, looped = parity.run_sequence_numpy(parity.CONFIG, shield_np.shield_init(parity.CONFIG, np.float64),
                                          sequence)
    parity.assert_fields_match(looped, expected, FLOAT64, f"numpy sequence[{kind}]")
