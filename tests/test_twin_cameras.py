"""The digital twin's cameras: rendered where the robot's cameras are (their intrinsics and extrinsics, the
OpenCV projection the RealSense driver's frames follow), delivered at their rate on the twin's clock through
the `hardware.cameras.Camera` interface, and, end to end, a twin trial whose proposals went through the vision
client records both videos on the F/T trace's clock and replays as one rerun recording."""

from __future__ import annotations

import math

import numpy as np
import pytest

import mujoco  # noqa: F401  (the twin needs the sim extra)

from envs.scene import SceneConfig, camera_mounts
from hardware import robot_runs
from paco_jax.config import CandidateKind
from hardware.aubo import rotvec_to_matrix
from hardware.cameras import Camera, FrameLimits, frame_verdict
from hardware.recorder import read_trial
from hardware.twin import Twin, TwinTask
from hardware.twin_cameras import DEPTH_SCALE_M, TwinCameraSpec, nominal_intrinsics, nominal_specs, open_rig
from hardware.video import decode_color, read_trial_cameras

SIZE = (160, 120)


def opencv_pixel(spec, point_parent):
    """Column, row of a point given in the camera's parent frame, by the pinhole of `hardware.cameras`."""
    local = spec.extrinsics.rotation.T @ (np.asarray(point_parent) - spec.extrinsics.translation_m)
    k = spec.intrinsics
    return k.fx * local[0] / local[2] + k.ppx, k.fy * local[1] / local[2] + k.ppy, local[2]


@pytest.fixture(scope="module")
def tilted_twin():
    # a yawed and tilted tool, so the wrist camera's frame differs from the world's
    return Twin(TwinTask(start_offset=(0.001, -0.001, 0.002, 0.05, -0.04, 0.3)))


@pytest.fixture(scope="module")
def rig(tilted_twin):
    return open_rig(tilted_twin, width=SIZE[0], height=SIZE[1], latency_s=0.03)


def test_a_point_lands_on_the_pixel_and_depth_the_cameras_calibration_says(tilted_twin, rig):
    rig.reset()
    rig.poll()
    tilted_twin.step(30)
    rig.poll()
    frames = {role: camera.latest() for role, camera in rig.cameras.items()}
    assert all(frame is not None for frame in frames.values())
    state = tilted_twin.kinematics()
    scene = tilted_twin.scene
    # external (base frame): a point on the front rim's top face of the port block
    port = np.asarray(tilted_twin.task.port_position_m)
    rim = port + np.array([0.0, -(scene.block_half_width_m - 0.002), 0.0])
    # wrist (tool frame): a point on the connector's -y face, 6 mm above the tip, seen from the bracket
    face_tool = np.array([0.0, -scene.peg_half_width_m, 0.006])
    for role, point in (("external", rim), ("wrist", face_tool)):
        spec = rig.specs[role]
        column, row, depth_m = opencv_pixel(spec, point)
        frame = frames[role]
        assert 5 <= column < SIZE[0] - 5 and 5 <= row < SIZE[1] - 5
        seen = frame.depth[int(round(row)), int(round(column))] * DEPTH_SCALE_M
        assert seen == pytest.approx(depth_m, abs=0.002), role
    # the wrist camera rides on the tool: the connector stays where the tool-frame extrinsics put it although
    # the tool is yawed 0.3 rad; through the world frame the same point is where the TCP pose moves it
    world = state["tip_xpos"] + state["tip_xmat"] @ face_tool
    assert np.allclose(rotvec_to_matrix(tilted_twin.tcp_pose()[3:]), state["tip_xmat"], atol=1e-9)
    assert np.linalg.norm(world - (state["tip_xpos"] + face_tool)) > 1e-3


def test_frames_come_at_the_rate_on_the_twin_clock_and_a_reset_forgets_the_old_scene(tilted_twin, rig):
    assert all(isinstance(camera, Camera) for camera in rig.cameras.values())
    tilted_twin.reset()
    rig.reset()
    assert all(camera.latest() is None for camera in rig.cameras.values())
    stamps = {role: [] for role in rig.cameras}
    for camera in rig.cameras.values():
        camera.subscribe(lambda frame, out=stamps: out[frame.role].append((frame.stamp_s, frame.arrival_s)))
    for _ in range(400):  # 0.4 s of 1 kHz physics
        tilted_twin.step(1)
        rig.poll()
    for role, seen in stamps.items():
        captures = np.array([s for s, _a in seen])
        arrivals = np.array([a for _s, a in seen])
        assert len(captures) == 12  # 0.0, 1/30, ... captured; the last ones still in flight (30 ms latency)
        assert np.allclose(np.diff(captures), 1 / 30, atol=1.01e-3)  # on the 1 ms physics grid
        assert np.allclose(arrivals - captures, 0.03)
        frame = rig.cameras[role].latest()
        assert frame_verdict(frame, tilted_twin.clock(), FrameLimits()).admissible
        assert frame.color.shape == (SIZE[1], SIZE[0], 3) and frame.depth.dtype == np.uint16
        info = rig.cameras[role].info()
        assert info.intrinsics == rig.specs[role].intrinsics and info.extrinsics is rig.specs[role].extrinsics


def test_the_nominal_specs_are_the_scenes_mounts_and_bad_specs_name_the_field():
    specs = nominal_specs(SceneConfig(), width=320, height=240)
    overview, wrist = camera_mounts(SceneConfig())
    assert np.allclose(specs["wrist"].extrinsics.translation_m, wrist.pos)
    assert np.allclose(specs["external"].extrinsics.translation_m, overview.pos)
    # the optical axis (z) of each is the MuJoCo camera's -z: toward what the mount looks at
    x, y = np.asarray(wrist.xyaxes[:3]), np.asarray(wrist.xyaxes[3:])
    assert np.allclose(specs["wrist"].extrinsics.rotation[:, 2], -np.cross(x, y))
    k = specs["external"].intrinsics
    assert (k.width, k.height, k.fx) == (320, 240, pytest.approx(307.5))
    assert math.degrees(2 * math.atan(240 / 2 / k.fy)) == pytest.approx(42.6, abs=0.1)  # a D400's vertical FOV
    with pytest.raises(ValueError, match="4:3"):
        nominal_intrinsics(320, 200)
    distorted = nominal_intrinsics(320, 240).__class__(320, 240, 300.0, 300.0, 160.0, 120.0, "brown_conrady",
                                                        (0.1, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="undistorted pinhole"):
        TwinCameraSpec("wrist", distorted, specs["wrist"].extrinsics)
    with pytest.raises(ValueError, match="parent 'tool'"):
        TwinCameraSpec("wrist", k, specs["external"].extrinsics)


def test_a_twin_trial_through_the_vision_client_records_both_videos_on_the_ft_clock_and_replays(tmp_path):
    options = robot_runs.Options(action="run", out=tmp_path, robot="twin", direct=True, pace="fast",
                                 methods=("oracle",), trials=1, cameras=True, camera_size=SIZE)
    results = robot_runs.run_command(options)
    (path, result), = results
    assert result.task_success, result.stop_reason  # the oracle still inserts when it sees through the cameras
    trial = read_trial(path)
    assert set(trial.header["cameras"]) == {"wrist", "external"}
    assert trial.header["camera_source"]["kind"] == "twin"
    streams = read_trial_cameras(path, trial.header)
    time_s = trial.samples["time_s"]
    for role, stream in streams.items():
        assert not stream.cut and stream.num_frames >= 10
        stamps = stream.meta["stamp_s"]
        assert stamps[0] <= time_s[0] + 1e-9 and stamps[-1] <= time_s[-1] + 1e-9  # frames on the loop's clock
        assert np.allclose(np.diff(stamps), 1 / 30, atol=1.01e-3)
        assert stream.info.intrinsics.width == SIZE[0]
        index, image = next(decode_color(stream, [stream.num_frames - 1]))
        assert image.shape == (SIZE[1], SIZE[0], 3) and image.std() > 5  # a scene, not a blank
    # every accepted proposal was issued at the capture stamp of a recorded frame (the vision client's rule)
    accepted = trial.samples["accepted"] & (trial.samples["candidate"] == int(CandidateKind.FRESH))
    issued = time_s[accepted] - trial.samples["proposal_freshness_s"][accepted]
    captured = np.concatenate([stream.meta["stamp_s"] for stream in streams.values()])
    assert accepted.sum() > 20
    assert np.all(np.min(np.abs(issued[:, None] - captured[None, :]), axis=1) < 1e-6)
    vision = trial.outcome["client_counters"]["vision"]
    # refused only before the first frame of the new scene arrived (captured at the reset, 30 ms in flight)
    assert vision["admitted"] > 20 and vision["refused"] == vision["refused_missing"] == round(0.03 / 0.004)
    kinds = [event.kind for event in trial.events]
    assert kinds.count("vision_refused") == 1 and kinds.count("vision_resumed") == 1
    # `paco robot view TRIAL`: one rerun recording with both videos and the F/T trace
    from hardware import trial_view

    summary = trial_view.record_trial_view(path, tmp_path / "trial.rrd")
    assert summary["frames"] == {role: stream.num_frames for role, stream in streams.items()}
    assert summary["samples"] == trial.num_samples and (tmp_path / "trial.rrd").stat().st_size > 10_000


def test_cameras_need_the_in_process_twin(tmp_path):
    with pytest.raises(robot_runs.RunError, match="--direct"):
        robot_runs.camera_settings(robot_runs.Options(action="run", out=tmp_path, robot="twin", direct=False,
                                                      cameras=True))
