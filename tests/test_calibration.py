"""F/T calibration: rotation helper, least-squares recovery of bias / mass / centre of mass from noisy static
poses, refusal of degenerate pose sets, compensation, and the JSON file's round trip and validation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hardware.calibration import Calibration, as_rotation_matrices, calibrate, rotvec_to_matrix
from hardware.interfaces import WrenchSample

BIAS = np.array([1.5, -2.0, 0.7, 0.12, -0.05, 0.02])  # N, N m
MASS_KG = 0.85
CENTER_M = np.array([0.004, -0.012, 0.065])
FORCE_NOISE_N, TORQUE_NOISE_NM = 0.05, 0.002
PLANTED = Calibration(BIAS, MASS_KG, CENTER_M)
WRENCH_TOLERANCE = np.array([0.1] * 3 + [0.005] * 3)  # N, N m: a few standard errors of the 12-pose fit


def assert_wrench_close(actual, expected):
    error = np.abs(np.asarray(actual) - np.asarray(expected))
    assert np.all(error <= WRENCH_TOLERANCE), f"error {error} exceeds {WRENCH_TOLERANCE}"


def quarter_turn_mount():
    return rotvec_to_matrix([0.0, 0.0, math.pi / 2])  # sensor frame turned 90 deg about the TCP z axis


def static_readings(rotvecs, planted=PLANTED, seed=0, contact=None):
    """What the sensor reads in each pose: bias + tool weight (+ contact) + white noise."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(size=(len(rotvecs), 6)) * np.array([FORCE_NOISE_N] * 3 + [TORQUE_NOISE_NM] * 3)
    load = np.zeros(6) if contact is None else contact
    return np.array([planted.bias_n_nm + planted.gravity_wrench(rotvec) + load for rotvec in rotvecs]) + noise


def spread_poses(count=12, seed=1):
    """Tool orientations spread over the sphere, as a calibration routine would visit them."""
    return np.random.default_rng(seed).normal(size=(count, 3)) * 1.3


# --- rotations ---------------------------------------------------------------------------------------------

def test_rotvec_to_matrix_turns_x_into_y_about_z():
    np.testing.assert_allclose(rotvec_to_matrix([0, 0, math.pi / 2]) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rotvec_to_matrix([math.pi, 0, 0]) @ [0, 0, 1], [0, 0, -1], atol=1e-15)
    np.testing.assert_array_equal(rotvec_to_matrix(np.zeros(3)), np.eye(3))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=3, max_size=3).map(np.array))
def test_rotvec_to_matrix_gives_a_rotation_that_keeps_its_axis(rotvec):
    matrix = rotvec_to_matrix(rotvec)
    np.testing.assert_allclose(matrix.T @ matrix, np.eye(3), atol=1e-12)
    assert np.linalg.det(matrix) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(matrix @ rotvec, rotvec, atol=1e-12 * max(1.0, np.linalg.norm(rotvec)))


def test_rotvec_to_matrix_is_smooth_through_tiny_angles():
    tiny = np.array([1e-9, -2e-9, 3e-9])
    skew = np.array([[0, -tiny[2], tiny[1]], [tiny[2], 0, -tiny[0]], [-tiny[1], tiny[0], 0]])
    np.testing.assert_allclose(rotvec_to_matrix(tiny), np.eye(3) + skew, atol=1e-17)
    batch = rotvec_to_matrix(np.stack([tiny, [0.0, 0.0, 1.0]]))
    assert batch.shape == (2, 3, 3)
    np.testing.assert_allclose(batch[1], rotvec_to_matrix([0.0, 0.0, 1.0]))


def test_rotation_input_is_checked_naming_the_bad_pose():
    matrices = rotvec_to_matrix(spread_poses(4))
    matrices[2] = matrices[2] * 1.01
    with pytest.raises(ValueError, match=r"rotations\[2\] is not a rotation"):
        as_rotation_matrices(matrices)
    with pytest.raises(ValueError, match="rotation vector 1 is not finite"):
        as_rotation_matrices([[0, 0, 0], [np.nan, 0, 0]])
    with pytest.raises(ValueError, match=r"\(N, 3\) rotation vectors or \(N, 3, 3\) matrices"):
        as_rotation_matrices(np.zeros((4, 4)))


# --- the fit -----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("as_matrices", [False, True], ids=["rotvecs", "matrices"])
@pytest.mark.parametrize("mount", [None, "quarter_turn"])
def test_calibrate_recovers_planted_bias_mass_and_center_from_noisy_static_poses(as_matrices, mount):
    mount_matrix = None if mount is None else quarter_turn_mount()
    planted = Calibration(BIAS, MASS_KG, CENTER_M, sensor_rotation_in_tcp=np.eye(3) if mount is None else mount_matrix)
    poses = spread_poses(12)
    readings = static_readings(poses, planted)
    fitted = calibrate(rotvec_to_matrix(poses) if as_matrices else poses, readings,
                       sensor_rotation_in_tcp=mount_matrix)
    # Tolerances: about 3 standard errors of 12 poses at 0.05 N / 0.002 N m noise.
    np.testing.assert_allclose(fitted.bias_n_nm[:3], BIAS[:3], atol=0.05)
    np.testing.assert_allclose(fitted.bias_n_nm[3:], BIAS[3:], atol=0.002)
    assert fitted.mass_kg == pytest.approx(MASS_KG, abs=0.005)
    np.testing.assert_allclose(fitted.center_of_mass_m, CENTER_M, atol=0.001)
    assert fitted.pose_count == 12 and 1.0 <= fitted.condition_number < 10.0
    # the residual is the noise that no model term can explain (10 unknowns from 72 equations)
    assert 0.5 * FORCE_NOISE_N < fitted.residual_force_rms_n < 1.2 * FORCE_NOISE_N
    assert 0.5 * TORQUE_NOISE_NM < fitted.residual_torque_rms_nm < 1.2 * TORQUE_NOISE_NM


def test_calibrate_is_exact_on_noiseless_data_from_three_orthogonal_poses():
    poses = np.array([[0.0, 0.0, 0.0], [math.pi / 2, 0.0, 0.0], [0.0, math.pi / 2, 0.0]])
    readings = np.array([BIAS + PLANTED.gravity_wrench(pose) for pose in poses])
    fitted = calibrate(poses, readings)
    np.testing.assert_allclose(fitted.bias_n_nm, BIAS, atol=1e-12)
    assert fitted.mass_kg == pytest.approx(MASS_KG, abs=1e-12)
    np.testing.assert_allclose(fitted.center_of_mass_m, CENTER_M, atol=1e-12)


def test_compensated_wrench_is_the_contact_wrench_in_a_new_pose():
    fitted = calibrate(spread_poses(12), static_readings(spread_poses(12)))
    contact = np.array([3.0, -1.0, 12.0, 0.2, 0.1, -0.05])
    new_pose = np.array([2.0, -0.4, 0.3])
    raw = BIAS + PLANTED.gravity_wrench(new_pose) + contact
    assert_wrench_close(fitted.compensate(raw, new_pose), contact)
    np.testing.assert_allclose(fitted.compensate(raw, rotvec_to_matrix(new_pose)),
                               fitted.compensate(raw, new_pose), atol=1e-12)
    # without compensation the tool's weight (8.3 N) would read as contact
    assert np.abs(raw - contact).max() > 5.0


def test_a_sensor_with_the_opposite_sign_convention_fits_a_negative_mass_and_still_compensates():
    flipped = Calibration(BIAS, -MASS_KG, CENTER_M)
    poses = spread_poses(12)
    fitted = calibrate(poses, static_readings(poses, flipped))
    assert fitted.mass_kg == pytest.approx(-MASS_KG, abs=0.005)
    raw = flipped.bias_n_nm + flipped.gravity_wrench(poses[0])
    assert_wrench_close(fitted.compensate(raw, poses[0]), np.zeros(6))


def test_calibrate_refuses_fewer_than_three_poses():
    poses = spread_poses(2)
    with pytest.raises(ValueError, match="at least 3 static poses, got 2"):
        calibrate(poses, static_readings(poses))


@pytest.mark.parametrize("poses", [
    [[0.0, 0.0, angle] for angle in (0.0, 1.0, 2.0, 3.0)],  # turns about the vertical only: gravity never moves
    [[math.pi, 0.0, 0.0], [math.pi + 0.02, 0.0, 0.0], [math.pi, 0.02, 0.0], [math.pi - 0.02, 0.0, 0.0]],
], ids=["about-vertical", "tilts-of-1-deg"])
def test_calibrate_refuses_pose_sets_that_do_not_pin_the_unknowns(poses):
    with pytest.raises(ValueError, match="condition number .* exceeds max_condition 1000"):
        calibrate(poses, static_readings(poses))


def test_calibrate_rejects_nonfinite_or_mismatched_wrenches_and_inconsistent_data():
    poses = spread_poses(5)
    readings = static_readings(poses)
    readings[3, 4] = np.nan
    with pytest.raises(ValueError, match=r"wrenches\[3\] is not finite"):
        calibrate(poses, readings)
    with pytest.raises(ValueError, match=r"shape \(5, 6\)"):
        calibrate(poses, np.zeros((4, 6)))
    # torques that no rigid tool makes: large, constant-free and uncorrelated with gravity
    rng = np.random.default_rng(3)
    nonsense = np.hstack([np.full((5, 3), 1e-4), rng.normal(size=(5, 3)) * 50.0])
    with pytest.raises(ValueError, match="centre of mass"):
        calibrate(poses, nonsense)


def test_compensate_propagates_nonfinite_input_and_rejects_wrong_shapes():
    raw = np.full(6, np.nan)
    assert np.all(np.isnan(PLANTED.compensate(raw, np.zeros(3))))  # the loop's finiteness check then holds
    assert not np.all(np.isfinite(PLANTED.compensate(np.zeros(6), [np.inf, 0, 0])))
    with pytest.raises(ValueError, match=r"raw_wrench must have shape \(6,\)"):
        PLANTED.compensate(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="rotation must be"):
        PLANTED.compensate(np.zeros(6), np.zeros(4))


def test_compensate_sample_keeps_the_stamp_and_sequence():
    sample = WrenchSample(BIAS + PLANTED.gravity_wrench(np.zeros(3)), stamp_s=12.5, sequence=7)
    compensated = PLANTED.compensate_sample(sample, np.zeros(3))
    assert (compensated.stamp_s, compensated.sequence) == (12.5, 7)
    np.testing.assert_allclose(compensated.wrench, np.zeros(6), atol=1e-12)


def test_calibration_fields_are_read_only():
    with pytest.raises(ValueError):
        PLANTED.bias_n_nm[0] = 0.0
    with pytest.raises(ValueError, match=r"center_of_mass_m must have shape \(3,\)"):
        Calibration(BIAS, 1.0, np.zeros(2))


# --- the file ----------------------------------------------------------------------------------------------

def fitted_calibration():
    poses = spread_poses(8)
    return calibrate(poses, static_readings(poses), sensor_rotation_in_tcp=quarter_turn_mount())


def test_save_then_load_gives_back_every_field(tmp_path):
    original = fitted_calibration()
    path = tmp_path / "ft_calibration.json"
    original.save(path)
    loaded = Calibration.load(path)
    for name, value in original.to_dict().items():
        np.testing.assert_array_equal(np.asarray(loaded.to_dict()[name]), np.asarray(value), err_msg=name)
    assert list(tmp_path.iterdir()) == [path]  # the temporary file was renamed, not left behind
    text = json.loads(path.read_text())
    assert text["mass_kg"] == original.mass_kg and len(text["bias_n_nm"]) == 6


def _corrupt(fields, name, value):
    fields = dict(fields)
    if value is _DELETE:
        del fields[name]
    else:
        fields[name] = value
    return fields


_DELETE = object()


@pytest.mark.parametrize("name, value, message", [
    ("bias_n_nm", [0.0] * 5, r"bias_n_nm must have shape \(6,\)"),
    ("bias_n_nm", [0.0, float("nan"), 0, 0, 0, 0], "bias_n_nm must be finite"),
    ("mass_kg", "heavy", "mass_kg must be a finite number"),
    ("mass_kg", float("inf"), "mass_kg must be a finite number"),
    ("center_of_mass_m", [0.0, 0.0, 5.0], "center_of_mass_m .* farther than 1.0 m"),
    ("gravity_m_s2", [0.0, 0.0, 0.0], "gravity_m_s2 must be a non-zero vector"),
    ("sensor_rotation_in_tcp", [[1, 0, 0], [0, 1, 0], [0, 0, 2]], "sensor_rotation_in_tcp.* is not a rotation"),
    ("pose_count", 2, "pose_count must be an int >= 3"),
    ("pose_count", 3.5, "pose_count must be an int >= 3"),
    ("condition_number", 0.5, "condition_number must be >= 1.0"),
    ("residual_force_rms_n", -0.1, "residual_force_rms_n must be >= 0.0"),
    ("version", 2, "format/version"),
    ("residual_torque_rms_nm", _DELETE, r"missing field\(s\) \['residual_torque_rms_nm'\]"),
    ("bias", [0.0] * 6, r"unknown field\(s\) \['bias'\]"),
])
def test_load_rejects_a_corrupted_file_naming_the_file_and_the_field(tmp_path, name, value, message):
    path = tmp_path / "ft_calibration.json"
    path.write_text(json.dumps(_corrupt(fitted_calibration().to_dict(), name, value)))
    with pytest.raises(ValueError, match=message) as error:
        Calibration.load(path)
    assert str(path) in str(error.value)


def test_load_rejects_a_truncated_file(tmp_path):
    path = tmp_path / "ft_calibration.json"
    fitted_calibration().save(path)
    path.write_text(path.read_text()[:-40])
    with pytest.raises(ValueError, match="not valid JSON"):
        Calibration.load(path)
    path.write_text("[1, 2, 3]")
    with pytest.raises(ValueError, match="expected a JSON object"):
        Calibration.load(path)
