"""The loop's side of the cameras: a proposal client that asks a vision service only about admissible frames.

Owns `VisionObservation` (the `paco_jax.observation.Observation` of a sample with the frames it was made from),
`VisionClient` (the proposal-client contract of `hardware.sources.AsyncClient` / `LockstepClient`: `start`,
`stop`, `submit`, `take`, `counters`, wrapped around one of them) and `vision_request` (the rule, as one
function: "may these frames be the basis of a fresh proposal at loop time t, and if so what is its issue
stamp?"). No JAX, no SDK: any `hardware.cameras.Camera` (RealSense, the twin's rendered cameras) serves.

What `submit(observation)` does, each control sample:

1. read every camera's newest frame (`Camera.latest`, which never blocks);
2. judge them with `hardware.cameras.views_verdict` at the sample's loop time: all present, finite,
   not future-dated, at most `FrameLimits.max_age_s` old, not flagged by the clock mapping, complete, within
   `max_view_skew_s` of each other, and at least one newer than what the previous request used;
3. admissible: pass the wrapped client a `VisionObservation` whose `time_s` is the *oldest frame's capture
   stamp* (so the proposal's `issued_s` is when the scene was seen, and the gate's 0.20 s timeout and 0.30 s
   freshness count from there), with the frames and the sample's own time (`loop_time_s`) attached;
   refused: pass nothing. The wrapped client then has no new reply; the gate sees MISSING and latches the
   last accepted proposal only while it is still fresh, then the shield holds and recovers as it does for
   any missing source. A stale frame therefore never becomes a fresh proposal: it never reaches the service.

Recording: every refusal is counted by reason (`counters()["vision"]`; a sample at which no camera has a
new frame yet counts as ``waiting``, not as refused); a change between admitted and
refused is reported once through `on_event(time_s, kind, data)` as ``vision_refused`` (with the reasons per
camera and the frames' ages) or ``vision_resumed`` (with how many samples were refused), so the trial record
(`TrialRecorder.event`) and the camera streams (`TrialCameras.event`) say when and why the arm went blind
without an event per 4 ms sample.
"""

from __future__ import annotations

from typing import Callable, Mapping, NamedTuple, Optional

from hardware.cameras import FrameLimits, FrameRefusal, ViewsVerdict, refusal_names, views_verdict
from paco_jax.observation import Observation

# An Observation whose `time_s` is the issue stamp (the oldest frame's capture time), with the frames it is
# about (`frames`: role -> RGBDFrame, `frames_time_s`) and the loop time of the sample that asked (`loop_time_s`).
VisionObservation = Observation


class VisionRequest(NamedTuple):
    observation: Optional[VisionObservation]  # None when refused
    verdict: ViewsVerdict
    frames: dict  # role -> the frame judged (None if the camera had none)


def vision_request(observation: Observation, cameras: Mapping, limits: FrameLimits = FrameLimits(), *,
                   last_used: Optional[Mapping[str, int]] = None) -> VisionRequest:
    """The rule as one function: judge the cameras' newest frames at `observation.time_s` and, if they may be
    the basis of a fresh proposal, build the observation to ask about (issue stamp = oldest frame)."""
    frames = {role: camera.latest() for role, camera in cameras.items()}
    verdict = views_verdict(frames, observation.time_s, limits, last_used=last_used)
    if not verdict.admissible:
        return VisionRequest(None, verdict, frames)
    asked = observation._replace(time_s=verdict.issue_stamp_s, frames=frames, frames_time_s=verdict.issue_stamp_s,
                                 loop_time_s=observation.time_s)
    return VisionRequest(asked, verdict, frames)


EventCallback = Callable[[float, str, dict], None]


class VisionClient:
    """Wraps a proposal client (`AsyncClient` or `LockstepClient`) so its service is only ever asked about
    admissible camera frames (see the module docstring). `cameras`: role -> Camera."""

    def __init__(self, client, cameras: Mapping, *, limits: FrameLimits = FrameLimits(),
                 on_event: Optional[EventCallback] = None):
        if not cameras:
            raise ValueError("VisionClient needs at least one camera")
        self.client, self.cameras, self.limits = client, dict(cameras), limits
        self._on_event = on_event
        self._last_used: dict = {}
        self._refused_run = 0
        self._refusing = False
        # waiting: no camera has a new frame since the last request (the normal case between 30 Hz frames at a
        # 250 Hz loop), not a refusal
        self._counts = {"admitted": 0, "waiting": 0, "refused": 0,
                        **{f"refused_{flag.name.lower()}": 0 for flag in FrameRefusal if flag != FrameRefusal.REUSED}}

    def start(self) -> None:
        self.client.start()

    def stop(self) -> None:
        self.client.stop()

    def take(self, now: float):
        return self.client.take(now)

    def submit(self, observation: Observation) -> None:
        request = vision_request(observation, self.cameras, self.limits, last_used=self._last_used)
        verdict = request.verdict
        if request.observation is not None:
            self._counts["admitted"] += 1
            self._last_used = {role: frame.sequence for role, frame in request.frames.items()}
            if self._refusing:
                self._event(observation.time_s, "vision_resumed", {"refused_samples": self._refused_run,
                                                                     "issue_stamp_s": verdict.issue_stamp_s})
            self._refusing, self._refused_run = False, 0
            self.client.submit(request.observation)
            return
        combined = 0
        for reason in verdict.reasons.values():
            combined |= int(reason)
        if combined == FrameRefusal.REUSED:
            self._counts["waiting"] += 1
            return
        self._counts["refused"] += 1
        for flag in FrameRefusal:
            if combined & int(flag) and flag != FrameRefusal.REUSED:
                self._counts[f"refused_{flag.name.lower()}"] += 1
        self._refused_run += 1
        if not self._refusing:
            self._refusing = True
            ages = {role: (None if frame is None else observation.time_s - frame.stamp_s)
                    for role, frame in request.frames.items()}
            self._event(observation.time_s, "vision_refused",
                        {"reasons": {role: refusal_names(r) for role, r in verdict.reasons.items()},
                         "age_s": ages, "skew_s": verdict.skew_s})

    def counters(self) -> dict:
        return {**self.client.counters(), "vision": dict(self._counts)}

    def drain_events(self) -> list:
        """The wrapped client's own events, for the trial record (a remote proposal link's,
        `hardware.remote_service.RemoteAsyncClient`); none for an in-process client."""
        drain = getattr(self.client, "drain_events", None)
        return drain() if drain is not None else []

    def _event(self, time_s: float, kind: str, data: dict) -> None:
        if self._on_event is not None:
            self._on_event(time_s, kind, data)
