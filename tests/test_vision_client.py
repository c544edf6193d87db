"""The vision client: a missing camera, a stale frame, a frame-drop burst and a timestamp jump are each
refused and recorded, and no proposal is ever issued from a frame that was not admissible; a proposal's issue
stamp is its oldest frame's capture time. First on the client alone, then through the 250 Hz loop on the
lock-step twin with the trial record."""

import math

import numpy as np
import pytest

from hardware.cameras import FrameLimits, frame_verdict
from hardware.sources import LockstepClient, oracle_service
from tests.test_proposals import numpy_observation
from hardware.vision_client import VisionClient, VisionObservation, vision_request
from tests.camera_builders import ClockedCamera

LOOP_DT_S = 0.004


def observation(time_s):
    return numpy_observation(time_s=time_s, binding=0)


class Clock:
    def __init__(self, now=10.0):
        self.now = now

    def __call__(self):
        return self.now


class RecordingService:
    """oracle_service that remembers what it was asked about."""

    def __init__(self):
        self.calls = []

    def __call__(self, request):
        assert isinstance(request, VisionObservation)
        self.calls.append(request)
        return oracle_service(request)


def run_client(cameras, seconds, *, limits=FrameLimits(), start_s=10.0):
    """Drive a VisionClient around a LockstepClient at the loop rate; return (service, proposals, events, client)."""
    clock = cameras[0].clock
    service, events, proposals = RecordingService(), [], []
    inner = LockstepClient(service, source_id=3, context_id=0, latency_s=0.01)
    client = VisionClient(inner, {camera.role: camera for camera in cameras}, limits=limits,
                          on_event=lambda t, kind, data: events.append((t, kind, data)))
    client.start()
    for k in range(int(round(seconds / LOOP_DT_S))):
        clock.now = start_s + k * LOOP_DT_S
        proposal = client.take(clock.now)
        if bool(proposal.present):
            proposals.append(proposal)
        client.submit(observation(clock.now))
    client.stop()
    return service, proposals, events, client


def assert_every_request_was_admissible(service, limits=FrameLimits()):
    for request in service.calls:
        for frame in request.frames.values():
            assert frame_verdict(frame, request.loop_time_s, limits).admissible, frame
        assert request.time_s == min(f.stamp_s for f in request.frames.values())


def test_good_frames_give_proposals_issued_at_the_frames_capture_time():
    clock = Clock()
    camera = ClockedCamera(clock, t0=9.9)  # streaming before the trial starts
    service, proposals, events, client = run_client([camera], 1.0)
    assert len(service.calls) >= 25 and events == []
    assert_every_request_was_admissible(service)
    stamps = {f.stamp_s for f in camera.delivered}
    assert all(float(p.issued_s) in stamps for p in proposals)  # issued when the scene was seen
    assert all(float(p.received_s) - float(p.issued_s) < 0.1 for p in proposals)
    counts = client.counters()["vision"]
    assert counts["admitted"] == len(service.calls) and counts["refused"] == 0 and counts["waiting"] > 0


def test_a_missing_camera_gives_no_proposal_and_is_recorded_once():
    clock = Clock()
    camera = ClockedCamera(clock, t0=10.0, plan=lambda k: None)  # never delivers a frame
    service, proposals, events, client = run_client([camera], 0.5)
    assert service.calls == [] and proposals == []
    assert [kind for _t, kind, _d in events] == ["vision_refused"]
    assert events[0][2]["reasons"] == {"wrist": ["MISSING"]}
    assert client.counters()["vision"]["refused_missing"] == 125


def test_a_camera_that_goes_stale_stops_the_proposals_within_the_age_limit_and_resumes():
    clock = Clock()
    limits = FrameLimits(max_age_s=0.10)
    # frames 0..14 normal; 15..29 lost (unplugged half a second); then back
    camera = ClockedCamera(clock, t0=9.9, plan=lambda k: None if 18 <= k < 33 else {})
    service, proposals, events, client = run_client([camera], 1.5, limits=limits)
    assert_every_request_was_admissible(service, limits)
    last_good, back = 9.9 + 17 / 30, 9.9 + 33 / 30  # captures of the last frame before and the first after
    last_before = max(r.loop_time_s for r in service.calls if r.time_s < back)
    assert last_before - last_good <= limits.max_age_s
    kinds = [kind for _t, kind, _d in events]
    assert kinds == ["vision_refused", "vision_resumed"]
    refused_at, _kind, data = events[0]
    # the last frame is stale, and it was already used: both are said
    assert data["reasons"] == {"wrist": ["STALE", "REUSED"]} and data["age_s"]["wrist"] > limits.max_age_s
    assert refused_at - last_good == pytest.approx(limits.max_age_s, abs=LOOP_DT_S + 1e-9)
    assert events[1][2]["issue_stamp_s"] == pytest.approx(back)
    assert all(not (last_good < float(p.issued_s) < back) for p in proposals)


def test_frames_late_on_arrival_are_never_asked_about():
    clock = Clock()
    # frames 10..19 arrive 0.25 s after capture (a USB stall): stale on arrival
    camera = ClockedCamera(clock, t0=9.9, plan=lambda k: {"latency_s": 0.25} if 10 <= k < 20 else {})
    service, proposals, events, _client = run_client([camera], 1.5)
    assert_every_request_was_admissible(service)
    asked = {r.frames["wrist"].device_frame_number - 1000 for r in service.calls}
    assert asked.isdisjoint(range(10, 20))
    assert "STALE" in events[0][2]["reasons"]["wrist"]


def test_a_drop_burst_only_delays_the_next_proposal_until_the_next_good_frame():
    clock = Clock()
    camera = ClockedCamera(clock, t0=9.9, plan=lambda k: None if 10 <= k < 13 else {})  # 3 frames lost
    service, proposals, events, _client = run_client([camera], 1.0)
    assert_every_request_was_admissible(service)
    asked = sorted(r.frames["wrist"].device_frame_number - 1000 for r in service.calls)
    assert 9 in asked and 13 in asked and not set(asked) & {10, 11, 12}
    # 0.1 s without a new frame is at the age limit: the burst is refused only if it outlasts it
    assert all(kind in ("vision_refused", "vision_resumed") for _t, kind, _d in events)


def test_a_frame_with_a_jumped_stamp_is_never_asked_about():
    clock = Clock()
    camera = ClockedCamera(clock, t0=9.9, plan=lambda k: {"clock_jump": True} if k in (8, 9) else {})
    service, proposals, events, client = run_client([camera], 1.0)
    assert_every_request_was_admissible(service)
    asked = {r.frames["wrist"].device_frame_number - 1000 for r in service.calls}
    assert not asked & {8, 9}
    assert events[0][2]["reasons"] == {"wrist": ["CLOCK_JUMP"]} and client.counters()["vision"]["refused_clock_jump"] > 0


def test_two_cameras_issue_at_the_older_frame_and_one_stale_view_refuses_both():
    clock = Clock()
    wrist = ClockedCamera(clock, role="wrist", t0=10.0)
    external = ClockedCamera(clock, role="external", t0=10.011, fps=15.0,
                             plan=lambda k: None if k >= 8 else {})  # the external camera dies after 0.5 s
    service, proposals, events, _client = run_client([wrist, external], 1.0)
    assert_every_request_was_admissible(service)
    assert all(set(r.frames) == {"wrist", "external"} for r in service.calls)
    assert all(r.time_s == min(r.frames["wrist"].stamp_s, r.frames["external"].stamp_s) for r in service.calls)
    last_external = 10.011 + 7 / 15
    assert max(r.loop_time_s for r in service.calls) <= last_external + FrameLimits().max_age_s + 1e-9
    # the wrist keeps delivering, so the views drift apart (SKEW) before the external frame is even stale
    assert events[-1][1] == "vision_refused" and events[-1][0] > last_external
    assert set(events[-1][2]["reasons"]["external"]) <= {"SKEW", "STALE"}


def test_vision_request_is_the_rule_as_one_function():
    clock = Clock(10.05)
    camera = ClockedCamera(clock, t0=10.0)
    request = vision_request(observation(10.05), {"wrist": camera})  # frame 1 (10.033) arrives at 10.063
    assert request.observation is not None and request.observation.time_s == 10.0
    assert request.observation.loop_time_s == 10.05 and request.observation.stage == 0
    again = vision_request(observation(10.051), {"wrist": camera}, last_used={"wrist": request.frames["wrist"].sequence})
    assert again.observation is None and math.isnan(again.verdict.issue_stamp_s)
    with pytest.raises(ValueError, match="at least one camera"):
        VisionClient(LockstepClient(oracle_service, source_id=0, context_id=0), {})


# ------------------------------------------------------------------------------------------- through the loop

import mujoco  # noqa: E402, F401  (the dev extra installs it: missing, the run fails rather than skips)


def test_through_the_loop_on_the_twin_a_blind_spell_is_recorded_and_never_becomes_a_fresh_proposal(tmp_path):
    from hardware.calibration import calibrate
    from hardware.loop import (LockstepPacer, LoopContext, LoopSettings, collect_static_poses, make_supervisor,
                               pose_metrics, run_trial, static_pose_set)
    from hardware.recorder import TrialRecorder, read_trial
    from hardware.robot_runs import twin_trial_task
    from hardware.twin import Twin, TwinRobot, TwinSensor, TwinTask

    task = TwinTask(belief_error_m=(0.0003, -0.0002, 0.0))
    twin = Twin(task)
    robot, sensor = TwinRobot(twin), TwinSensor(twin)
    robot.connect()
    sensor.start()
    home = twin.tcp_pose() + np.array([0, 0, 0.016, 0, 0, 0])
    calibration = calibrate(*collect_static_poses(robot, sensor, LockstepPacer(twin), static_pose_set(home)))
    twin.reset(task)
    settings = LoopSettings(max_time_s=2.0)
    trial_task = twin_trial_task(task)
    context = LoopContext(settings, trial_task, calibration, make_supervisor("shield", settings.shield),
                          pose_metrics(trial_task), privileged=True)  # the oracle's service reads the truth
    start = twin.clock()
    # streaming from 0.1 s before the trial; 0.3 s into it the camera is gone for 0.4 s (unplugged), then it
    # sends frames 0.25 s late for 0.2 s, then it recovers
    blind = range(12, 24)
    late = range(24, 30)
    camera = ClockedCamera(twin.clock, t0=start - 0.1, latency_s=0.02,
                           plan=lambda k: None if k in blind else ({"latency_s": 0.25} if k in late else {}))
    service = RecordingService()
    path = tmp_path / "vision.trial"
    with TrialRecorder(path, {"trial_id": "vision", "method": "oracle"}) as recorder:
        client = VisionClient(LockstepClient(service, source_id=1, context_id=0, latency_s=0.01), {"wrist": camera},
                              on_event=lambda t, kind, data: recorder.event(kind, t, **data))
        result = run_trial(robot, sensor, client, context, LockstepPacer(twin), recorder=recorder)
    trial = read_trial(path)
    assert_every_request_was_admissible(service)
    asked = {r.frames["wrist"].device_frame_number - 1000 for r in service.calls}
    assert asked and not asked & set(blind) and not asked & set(late)
    kinds = [event.kind for event in trial.events]
    assert "vision_refused" in kinds and "vision_resumed" in kinds
    refused = next(e for e in trial.events if e.kind == "vision_refused")
    assert refused.data["reasons"] == {"wrist": ["STALE", "REUSED"]}
    last_good = start - 0.1 + 11 / 30  # capture of the last frame before the camera went
    assert refused.time_s == pytest.approx(last_good + FrameLimits().max_age_s, abs=0.005)
    assert trial.outcome is not None and trial.outcome["client_counters"]["vision"]["refused_stale"] > 0
    # while blind the gate received nothing new: every proposal it used was issued from an admissible frame,
    # so its recorded freshness during the blind spell only grows until the latch expires
    time_s = trial.samples["time_s"]
    # from the last reply on that frame (within a policy period of the refusal) to the first good frame after
    spell = (time_s > last_good + FrameLimits().max_age_s + 0.02) & (time_s < start - 0.1 + 30 / 30)
    assert not trial.samples["proposal_present"][spell].any()
    assert np.all(np.isfinite(twin.targets)) and result.samples == trial.num_samples
