"""The camera contract: frame types validate what they hold, and the staleness rule refuses every frame that
must not be the basis of a fresh proposal, naming why."""

import dataclasses
import math

import numpy as np
import pytest

from hardware.cameras import (COUNTER_NAMES, Camera, CameraInfo, FrameLimits, FrameRefusal, Intrinsics, RGBDFrame,
                              RigidTransform, frame_verdict, refusal_names, views_verdict)

INTRINSICS = Intrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)


def frame(role="wrist", sequence=5, stamp_s=10.0, **changes):
    base = RGBDFrame(role=role, sequence=sequence, device_frame_number=100 + sequence, stamp_s=stamp_s,
                     arrival_s=stamp_s + 0.03, color=np.zeros((48, 64, 3), np.uint8),
                     depth=np.zeros((48, 64), np.uint16), depth_scale_m=0.001, intrinsics=INTRINSICS)
    return dataclasses.replace(base, **changes)


def test_a_fresh_complete_new_frame_is_admissible():
    verdict = frame_verdict(frame(), now_s=10.05, last_used_sequence=4)
    assert verdict.admissible and verdict.reasons == 0 and verdict.age_s == pytest.approx(0.05)


@pytest.mark.parametrize("case, make, now, expected", [
    ("missing", lambda: None, 10.0, FrameRefusal.MISSING),
    ("stale", lambda: frame(), 10.0 + FrameLimits().max_age_s + 1e-6, FrameRefusal.STALE),
    ("future", lambda: frame(stamp_s=10.02), 10.0, FrameRefusal.FUTURE),
    ("nan stamp", lambda: frame(stamp_s=math.nan), 10.0, FrameRefusal.NONFINITE_STAMP),
    ("inf stamp", lambda: frame(stamp_s=-math.inf), 10.0, FrameRefusal.NONFINITE_STAMP),
    ("clock jump", lambda: frame(clock_jump=True), 10.01, FrameRefusal.CLOCK_JUMP),
    ("reused", lambda: frame(sequence=4), 10.01, FrameRefusal.REUSED),
    ("no depth", lambda: frame(depth=None), 10.01, FrameRefusal.INCOMPLETE),
    ("wrong colour size", lambda: frame(color=np.zeros((47, 64, 3), np.uint8)), 10.01, FrameRefusal.INCOMPLETE),
    ("float colour", lambda: frame(color=np.zeros((48, 64, 3))), 10.01, FrameRefusal.INCOMPLETE),
    ("wrong depth dtype", lambda: frame(depth=np.zeros((48, 64), np.float32)), 10.01, FrameRefusal.INCOMPLETE),
])
def test_each_bad_frame_is_refused_with_its_reason(case, make, now, expected):
    verdict = frame_verdict(make(), now_s=now, last_used_sequence=4)
    assert not verdict.admissible and verdict.reasons == expected, (case, refusal_names(verdict.reasons))


def test_the_age_limit_is_inclusive_and_future_tolerance_absorbs_mapping_error():
    limits = FrameLimits(max_age_s=0.1, future_tolerance_s=0.005)
    assert frame_verdict(frame(stamp_s=10.0), 10.1, limits).admissible
    assert frame_verdict(frame(stamp_s=10.004), 10.0, limits).admissible
    assert frame_verdict(frame(stamp_s=10.006), 10.0, limits).reasons == FrameRefusal.FUTURE


def test_depth_is_optional_when_the_limits_say_so():
    assert frame_verdict(frame(depth=None), 10.01, FrameLimits(require_depth=False)).admissible


def test_views_issue_stamp_is_the_oldest_view_and_one_new_view_is_enough():
    frames = {"wrist": frame("wrist", sequence=7, stamp_s=10.00), "external": frame("external", sequence=3, stamp_s=10.02)}
    verdict = views_verdict(frames, 10.05, last_used={"wrist": 6, "external": 3})
    assert verdict.admissible and verdict.issue_stamp_s == 10.00 and verdict.skew_s == pytest.approx(0.02)
    again = views_verdict(frames, 10.05, last_used={"wrist": 7, "external": 3})
    assert not again.admissible and all(r == FrameRefusal.REUSED for r in again.reasons.values())
    assert math.isnan(again.issue_stamp_s)


def test_views_one_stale_or_missing_view_refuses_the_proposal():
    frames = {"wrist": frame("wrist", stamp_s=10.00), "external": None}
    verdict = views_verdict(frames, 10.01)
    assert not verdict.admissible and verdict.reasons == {"wrist": 0, "external": FrameRefusal.MISSING}
    stale = views_verdict({"wrist": frame("wrist", stamp_s=10.0), "external": frame("external", stamp_s=9.8)}, 10.01)
    assert stale.reasons["external"] & FrameRefusal.STALE and not stale.admissible


def test_views_too_far_apart_are_refused_as_skewed():
    frames = {"wrist": frame("wrist", stamp_s=10.00), "external": frame("external", stamp_s=10.07)}
    verdict = views_verdict(frames, 10.08, FrameLimits(max_age_s=0.2, max_view_skew_s=0.05))
    assert not verdict.admissible and all(r == FrameRefusal.SKEW for r in verdict.reasons.values())
    with pytest.raises(ValueError, match="no views"):
        views_verdict({}, 10.0)


def test_intrinsics_validate_and_map_to_opencv():
    with pytest.raises(ValueError, match="Intrinsics.fx"):
        Intrinsics(64, 48, 0.0, 50.0, 32, 24)
    with pytest.raises(ValueError, match="Intrinsics.model"):
        Intrinsics(64, 48, 50.0, 50.0, 32, 24, model="fisheye")
    with pytest.raises(ValueError, match="Intrinsics.coeffs"):
        Intrinsics(64, 48, 50.0, 50.0, 32, 24, coeffs=(0, 0, math.nan, 0, 0))
    distorted = Intrinsics(64, 48, 50.0, 50.0, 32, 24, "inverse_brown_conrady", (0.1, -0.02, 0.001, 0.0, 0.0))
    assert np.allclose(distorted.opencv_distortion(), [0.1, -0.02, 0.001, 0.0, 0.0])
    with pytest.raises(ValueError, match="no OpenCV equivalent"):
        Intrinsics(64, 48, 50.0, 50.0, 32, 24, "ftheta", (0.5, 0, 0, 0, 0)).opencv_distortion()
    assert not Intrinsics(64, 48, 50.0, 50.0, 32, 24, "ftheta").opencv_distortion().any()
    assert Intrinsics.from_dict(distorted.to_dict()) == distorted
    with pytest.raises(ValueError, match=r"missing field\(s\) \['ppy'\]"):
        Intrinsics.from_dict({k: v for k, v in distorted.to_dict().items() if k != "ppy"}, "cal.json")


def test_rigid_transform_checks_its_rotation_and_inverts():
    angle = 0.3
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    transform = RigidTransform(rotation, [0.1, 0.2, 0.3], "tool", "camera")
    assert np.allclose(transform.matrix @ transform.inverse().matrix, np.eye(4))
    again = RigidTransform.from_dict(transform.to_dict())
    assert np.array_equal(again.matrix, transform.matrix) and (again.parent, again.child) == ("tool", "camera")
    with pytest.raises(ValueError, match="not a rotation"):
        RigidTransform(np.diag([1.0, 1.0, -1.0]), np.zeros(3), "tool", "camera")
    with pytest.raises(ValueError, match="parent"):
        RigidTransform(np.eye(3), np.zeros(3), "", "camera")


def test_camera_info_ties_extrinsics_to_the_role():
    tool = RigidTransform(np.eye(3), np.zeros(3), "tool", "camera")
    CameraInfo("wrist", "1", "twin", 64, 48, 30.0, INTRINSICS, 0.001, tool)
    with pytest.raises(ValueError, match="parent 'base'"):
        CameraInfo("external", "2", "twin", 64, 48, 30.0, INTRINSICS, 0.001, tool)
    with pytest.raises(ValueError, match="intrinsics are 64x48 but the stream is 640x480"):
        CameraInfo("wrist", "1", "twin", 640, 480, 30.0, INTRINSICS, 0.001)
    info = CameraInfo("wrist", "1", "twin", 64, 48, 30.0, INTRINSICS, math.nan, tool, {"firmware": "x"})
    again = CameraInfo.from_dict(info.to_dict())
    assert again.serial == "1" and math.isnan(again.depth_scale_m) and again.extra == {"firmware": "x"}


def test_a_minimal_twin_style_camera_satisfies_the_protocol():
    class Rendered:
        def start(self): pass
        def stop(self): pass
        def latest(self): return frame()
        def info(self): return CameraInfo("wrist", "twin", "twin", 64, 48, 10.0, INTRINSICS, 0.001)
        def counters(self): return {name: 0 for name in COUNTER_NAMES}
        def subscribe(self, callback): pass
        def unsubscribe(self, callback): pass

    assert isinstance(Rendered(), Camera)
