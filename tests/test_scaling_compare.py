"""The scaling benchmark's identity check tells a changed verdict from a float rounded differently."""

import numpy as np

from benchmarks.scaling import compare_outcomes


def _outcome(success, depth, steps):
    return (np.asarray(success), np.asarray(depth, np.float32), np.asarray(steps, np.int32))


def test_identical_outcomes_are_bitwise_and_verdict_identical():
    a = _outcome([True, False], [0.0045, np.inf], [300, 750])
    same = compare_outcomes(a, a, rows=2)
    assert same == dict(bitwise=True, verdicts=True, max_relative_float_difference=0.0)


def test_an_ulp_is_not_a_verdict_change_but_a_flipped_success_is():
    a = _outcome([True, False], [0.0045, 0.001], [300, 750])
    ulp = _outcome([True, False], [np.nextafter(np.float32(0.0045), np.float32(1)), 0.001], [300, 750])
    moved = compare_outcomes(a, ulp, rows=2)
    assert not moved["bitwise"] and moved["verdicts"] and 0 < moved["max_relative_float_difference"] < 1e-6
    flipped = compare_outcomes(a, _outcome([True, True], [0.0045, 0.001], [300, 750]), rows=2)
    assert not flipped["verdicts"]
    # Rows past `rows` are not compared (strong scaling runs more instances than the reference).
    assert compare_outcomes(a, _outcome([True, True], [0.0045, 0.001], [300, 750]), rows=1)["bitwise"]


def test_a_finite_value_becoming_infinite_is_a_verdict_change():
    a = _outcome([False], [0.001], [750])
    b = _outcome([False], [np.inf], [750])
    assert not compare_outcomes(a, b, rows=1)["verdicts"]
