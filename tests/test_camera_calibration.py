"""Camera calibration on synthetic images of a ChArUco target rendered from known camera poses: the wrist
camera's hand-eye transform and the external camera's pose in the base frame are recovered within stated
tolerances; degenerate pose sets are refused; a poor calibration is never saved; the file validates every
field like the F/T calibration's.

Tolerances, with 2 grey levels of pixel noise, a 0.7 px blur and robot pose noise of 0.1 mm and 0.02 deg
per axis: the wrist camera (12 views, 0.30-0.45 m from a 30 mm-square board) in the tool frame within 0.5 mm
and 0.2 deg (over 10 seeds: worst 0.36 mm and 0.06 deg, median 0.16 mm); the external camera (20 views of a
40 mm-square board on the tool, 0.8 m away) in the base frame within 2.5 mm and 0.3 deg (over 10 seeds:
worst 1.6 mm and 0.14 deg, median 0.8 mm; the per-view PnP depth at that range dominates)."""

import dataclasses
import json

import numpy as np
import pytest

from hardware.camera_calibration import (EXTERNAL_TARGET, FIELD_NAMES, CalibrationTarget, CameraCalibration,
                                         PoorCalibration, QualityLimits, calibrate_capture, calibrate_external_camera,
                                         calibrate_wrist_camera, look_at, matrix_to_pose, motion_diversity,
                                         pose_to_matrix, render_target, save_capture, synthetic_capture,
                                         transform_error)
from hardware.cameras import CameraInfo, Intrinsics

INTRINSICS = Intrinsics(640, 480, 615.0, 615.0, 319.5, 239.5)


def detect_all(capture):
    return [capture["target"].detect(image, capture["intrinsics"]) for image in capture["images"]]


@pytest.fixture(scope="module")
def wrist():
    capture = synthetic_capture("wrist", views=12, seed=3)
    return capture, detect_all(capture)


@pytest.fixture(scope="module")
def external():
    capture = synthetic_capture("external", views=20, seed=4)
    return capture, detect_all(capture)


def test_a_rendered_target_is_detected_at_its_true_pose():
    target = CalibrationTarget()
    truth = np.linalg.inv(look_at([0.1, -0.05, -0.38], [0.105, 0.075, 0.0], roll_rad=0.3))  # camera over the board
    image = render_target(target, INTRINSICS, truth, rng=np.random.default_rng(0))
    view = target.detect(image, INTRINSICS)
    assert view is not None and len(view.ids) == 24
    translation, rotation = transform_error(view.T_cam_target, truth)
    assert translation < 0.5e-3 and rotation < 0.2 and view.reprojection_rms_px < 0.3
    assert target.detect(np.full((480, 640, 3), 128, np.uint8), INTRINSICS) is None


def test_the_wrist_cameras_hand_eye_transform_is_recovered(wrist, tmp_path):
    capture, views = wrist
    assert all(view is not None for view in views)
    calibration = calibrate_wrist_camera(capture["tool_poses"], views, capture["intrinsics"], serial="843112070001")
    translation, rotation = transform_error(calibration.matrix, capture["truth"])
    assert translation < 0.5e-3 and rotation < 0.2, (translation, rotation)
    other = np.eye(4)
    other[:3, :3], other[:3, 3] = calibration.other_rotation, calibration.other_translation_m
    assert transform_error(other, capture["other_truth"])[0] < 1e-3  # the target's place on the table
    assert calibration.failures() == [] and calibration.method.startswith("calibrateHandEye/")
    assert calibration.residual_translation_rms_m < 0.5e-3 and calibration.reprojection_rms_px < 1.0
    path = tmp_path / "wrist_camera.json"
    calibration.save(path)
    again = CameraCalibration.load(path)
    assert np.allclose(again.matrix, calibration.matrix) and again.serial == "843112070001"
    extrinsics = again.extrinsics
    assert (extrinsics.parent, extrinsics.child) == ("tool", "camera_color_optical")
    info = CameraInfo("wrist", "843112070001", "Intel RealSense D435I", 640, 480, 30.0, INTRINSICS, 0.001, extrinsics)
    assert np.allclose(info.extrinsics.matrix, calibration.matrix)


def test_the_external_cameras_pose_in_the_base_frame_is_recovered(external, tmp_path):
    capture, views = external
    calibration = calibrate_external_camera(capture["tool_poses"], views, capture["intrinsics"],
                                            target=capture["target"], serial="912345678")
    translation, rotation = transform_error(calibration.matrix, capture["truth"])
    assert translation < 2.5e-3 and rotation < 0.3, (translation, rotation)
    other = np.eye(4)
    other[:3, :3], other[:3, 3] = calibration.other_rotation, calibration.other_translation_m
    assert transform_error(other, capture["other_truth"])[0] < 1.5e-3  # the target's mount on the tool
    assert calibration.failures() == [] and calibration.extrinsics.parent == "base"
    calibration.save(tmp_path / "external_camera.json")
    assert CameraCalibration.load(tmp_path / "external_camera.json").target == EXTERNAL_TARGET


def test_a_capture_set_on_disk_calibrates_to_the_same_answer(wrist, tmp_path):
    capture, views = wrist
    save_capture(tmp_path / "capture", capture["images"], capture["tool_poses"], capture["intrinsics"], role="wrist",
                 serial="843112070001", target=capture["target"])
    from_disk, skipped = calibrate_capture(tmp_path / "capture")
    direct = calibrate_wrist_camera(capture["tool_poses"], views, capture["intrinsics"])
    assert skipped == [] and np.allclose(from_disk.matrix, direct.matrix, atol=1e-9)


def test_a_poor_calibration_is_refused_at_save_naming_the_measure_and_its_limit(wrist, tmp_path):
    capture, views = wrist
    rng = np.random.default_rng(7)
    shaken = [pose @ pose_to_matrix(np.concatenate([rng.normal(0, 0.004, 3), rng.normal(0, 0.01, 3)]))
              for pose in capture["tool_poses"]]  # a robot that lies by 4 mm and 0.6 deg per axis
    calibration = calibrate_wrist_camera(shaken, views, capture["intrinsics"])
    failures = calibration.failures()
    assert any(f.startswith("residual_translation_rms_m") and "limit <= 0.002" in f for f in failures), failures
    path = tmp_path / "poor.json"
    with pytest.raises(PoorCalibration, match="refusing to save a poor wrist camera calibration: residual_translation"):
        calibration.save(path)
    assert not path.exists()
    few = dataclasses.replace(calibrate_wrist_camera(capture["tool_poses"][:4], views[:4], capture["intrinsics"]))
    with pytest.raises(PoorCalibration, match=r"view_count 4 \(limit >= 8\)"):
        few.save(path)


def test_poses_turning_about_one_axis_or_too_few_views_are_refused(wrist):
    capture, views = wrist
    base = capture["tool_poses"][0]
    about_z = [base @ pose_to_matrix([0, 0, 0, 0, 0, angle]) for angle in np.linspace(0, 0.8, 6)]
    spread, ratio = motion_diversity(about_z)
    assert spread == pytest.approx(np.degrees(0.8)) and ratio < 1e-6
    with pytest.raises(ValueError, match="rotate the tool about at least two different axes"):
        calibrate_wrist_camera(about_z, views[:6], capture["intrinsics"])
    with pytest.raises(ValueError, match="at least 3 views"):
        calibrate_wrist_camera(capture["tool_poses"][:2], views[:2], capture["intrinsics"])
    with pytest.raises(ValueError, match=r"not found in view\(s\) \[1\]"):
        calibrate_wrist_camera(capture["tool_poses"][:4], [views[0], None, views[2], views[3]], capture["intrinsics"])
    with pytest.raises(ValueError, match="one pose per view"):
        calibrate_wrist_camera(capture["tool_poses"][:5], views[:4], capture["intrinsics"])


def test_the_file_is_validated_field_by_field(wrist, tmp_path):
    capture, views = wrist
    good = calibrate_wrist_camera(capture["tool_poses"], views, capture["intrinsics"]).to_dict()
    assert set(good) == set(FIELD_NAMES)

    def load(fields):
        path = tmp_path / "c.json"
        path.write_text(json.dumps(fields))
        return CameraCalibration.load(path)

    with pytest.raises(ValueError, match=r"missing field\(s\) \['axis_ratio'\]"):
        load({k: v for k, v in good.items() if k != "axis_ratio"})
    with pytest.raises(ValueError, match="format/version"):
        load({**good, "version": 2})
    with pytest.raises(ValueError, match="not a rotation"):
        load({**good, "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]})
    with pytest.raises(ValueError, match="parent of the wrist camera must be 'tool'"):
        load({**good, "parent": "base"})
    with pytest.raises(ValueError, match="residual_translation_rms_m must be a finite number"):
        load({**good, "residual_translation_rms_m": "small"})
    with pytest.raises(PoorCalibration, match=r"reprojection_rms_px 9 \(limit <= 2\)"):
        load({**good, "reprojection_rms_px": 9.0})  # a hand-edited file is checked like a fresh fit
    with pytest.raises(ValueError, match="Intrinsics.fx"):
        load({**good, "intrinsics": {**good["intrinsics"], "fx": -1}})
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        CameraCalibration.load(tmp_path / "bad.json")


def test_target_and_limits_validation_name_the_field():
    with pytest.raises(ValueError, match="marker_m .* must be smaller than square_m"):
        CalibrationTarget(square_m=0.02, marker_m=0.03)
    with pytest.raises(ValueError, match="not an OpenCV ArUco dictionary"):
        CalibrationTarget(dictionary="DICT_NOPE")
    with pytest.raises(ValueError, match="QualityLimits.min_views"):
        QualityLimits(min_views=2)
    with pytest.raises(ValueError, match="a pose is 6 finite numbers"):
        pose_to_matrix([0, 0, np.nan, 0, 0, 0])
    pose = np.array([0.1, -0.2, 0.3, 0.2, -0.1, 1.0])
    assert np.allclose(matrix_to_pose(pose_to_matrix(pose)), pose)
