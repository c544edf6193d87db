"""`python -m hardware.trial_view TRIAL --out trial.rrd`: one real-robot trial as one rerun recording, the
camera videos, the force/torque trace and the shield state on one timeline.

Owns the layout of that recording (the entity paths below, the timelines `TIME_TIMELINE` and
`SAMPLE_TIMELINE`, named as in `envs.recording` so sim and robot recordings read alike), `record_trial_view`
and the command (`main(argv)`, hooked under `paco robot view`). It reads a trial record
(`hardware.recorder.read_trial`) and the camera streams beside it (`hardware.video.read_trial_cameras`), cut
ones included (everything up to the last good frame is shown), and writes a `.rrd` file; it never opens a
viewer itself. No JAX.

Timeline `time`: seconds of the loop clock since the trial's first sample (frames captured just before it
are at negative times). Every 250 Hz sample is at its `time_s`, every video frame at its capture stamp
`stamp_s` (the loop-clock time `hardware.camera_clock` mapped it to), every event at its own time: that is
what makes the three line up. Timeline `sample`: the control sample index (trial rows only).

Entities:

* `cameras/<role>`: a pinhole with the stream's intrinsics (RDF); `cameras/<role>/rgb`: H.264 samples as a
  `VideoStream` (rerun decodes them; keyframes every second); `cameras/<role>/depth`: the 16-bit PNGs as
  `EncodedDepthImage` (metres from the stream's depth scale); `cameras/<role>/events`: the stream's events
  (disconnects, reconnects, timestamp jumps, refusals).
* `ft/force` (Fx, Fy, Fz) and `ft/torque` (Tx, Ty, Tz): the compensated wrench in task axes, N and N m.
* `shield/governor_mode`, `shield/tank_energy`, `shield/beta`, `shield/margin_min`, `shield/stage`,
  `shield/velocity_scale`, `proposal/accepted`, `proposal/freshness_s`, `task/insertion_depth_m`,
  `task/lateral_error_m`: scalars per sample.
* `events/trial`: the trial record's events; `trial/outcome`: the footer as markdown (or why it is cut).
"""

from __future__ import annotations

import argparse
import sys
import uuid
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from hardware.recorder import read_trial
from hardware.video import read_trial_cameras

TIME_TIMELINE = "time"
SAMPLE_TIMELINE = "sample"
SCALARS = {  # entity -> (trial field, series name)
    "shield/governor_mode": ("governor_mode", "governor mode (0 safe .. 5 stop)"),
    "shield/tank_energy": ("tank_energy", "tank energy E [J]"),
    "shield/beta": ("beta", "tank scale beta"),
    "shield/margin_min": ("margin_min", "min passivity margin"),
    "shield/stage": ("stage", "stage"),
    "shield/velocity_scale": ("velocity_scale", "velocity scale"),
    "proposal/accepted": ("accepted", "proposal accepted"),
    "proposal/freshness_s": ("proposal_freshness_s", "proposal age [s]"),
    "task/insertion_depth_m": ("insertion_depth_m", "insertion depth [m]"),
    "task/lateral_error_m": ("lateral_error_m", "lateral error [m]"),
}
FORCE_ENTITY, TORQUE_ENTITY = "ft/force", "ft/torque"
TRIAL_EVENTS_ENTITY, OUTCOME_ENTITY = "events/trial", "trial/outcome"


def camera_entity(role: str) -> str:
    return f"cameras/{role}"


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise SystemExit("hardware.trial_view writes a rerun recording and needs rerun-sdk: "
                         "pip install -e '.[viz]'") from None
    return rr


def _outcome_markdown(trial) -> str:
    if trial.outcome is None:
        return (f"# {trial.header.get('trial_id', trial.path.name)}: cut\n\nNo footer: the trial was cut "
                f"(a crash or a kill) after {trial.num_samples} samples"
                + (f"; {trial.discarded_bytes} bytes of torn tail discarded ({trial.tail_error})."
                   if trial.discarded_bytes else "."))
    lines = [f"# {trial.header.get('trial_id', trial.path.name)} ({trial.method})", ""]
    for key in ("task_success", "physical_success", "stop_reason", "final_depth_m", "final_lateral_error_m",
                "peak_lateral_force_n", "hard_violations", "soft_violations"):
        if key in trial.outcome:
            lines.append(f"- {key}: {trial.outcome[key]}")
    return "\n".join(lines)


def record_trial_view(trial_path, out_path, *, depth: bool = True) -> dict:
    """Write the recording of the trial at `trial_path` to `out_path` (.rrd). Returns a summary: the
    trial's start time on the loop clock, the number of samples, frames per camera, depth images per camera,
    events, and whether the trial and each stream were cut."""
    rr = _rerun()
    trial_path, out_path = Path(trial_path), Path(out_path)
    if out_path.suffix != ".rrd":
        raise ValueError(f"--out must be a .rrd file, got {str(out_path)!r}")
    trial = read_trial(trial_path)
    streams = read_trial_cameras(trial_path, trial.header)
    samples = trial.samples
    time_s = samples["time_s"]
    if not len(time_s):
        raise ValueError(f"{trial_path}: the trial has no samples to show")
    start_s = float(time_s[0])
    summary = {"start_s": start_s, "samples": trial.num_samples, "cut": trial.cut, "frames": {}, "depth": {},
               "stream_cut": {}, "events": len(trial.events)}
    rec = rr.RecordingStream("paco_robot_trial", recording_id=str(uuid.uuid4()))
    try:
        rec.save(out_path)
        indexes = [rr.TimeColumn(SAMPLE_TIMELINE, sequence=np.arange(trial.num_samples)),
                   rr.TimeColumn(TIME_TIMELINE, duration=time_s - start_s)]
        wrench = samples["wrench"]
        for entity, names, values in ((FORCE_ENTITY, ["Fx", "Fy", "Fz"], wrench[:, :3]),
                                      (TORQUE_ENTITY, ["Tx", "Ty", "Tz"], wrench[:, 3:])):
            rec.log(entity, rr.SeriesLines(names=names), static=True)
            rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=values), strict=True)
        for entity, (field, name) in SCALARS.items():
            rec.log(entity, rr.SeriesLines(names=[name]), static=True)
            rec.send_columns(entity, indexes=indexes, strict=True,
                             columns=rr.Scalars.columns(scalars=samples[field].astype(np.float64)))
        if trial.events:
            rec.send_columns(TRIAL_EVENTS_ENTITY, strict=True,
                             indexes=[rr.TimeColumn(TIME_TIMELINE, duration=[e.time_s - start_s for e in trial.events])],
                             columns=rr.TextLog.columns(text=[f"{e.kind}: {e.data}" for e in trial.events],
                                                        level=[rr.TextLogLevel.INFO] * len(trial.events)))
        rec.log(OUTCOME_ENTITY, rr.TextDocument(_outcome_markdown(trial), media_type=rr.MediaType.MARKDOWN),
                static=True)
        for role, stream in streams.items():
            _record_stream(rr, rec, stream, start_s, depth, summary)
        rec.flush()
    finally:
        rec.disconnect()
    return summary


def _record_stream(rr, rec, stream, start_s: float, depth: bool, summary: dict) -> None:
    base = camera_entity(stream.role)
    info = stream.info
    rec.log(base, rr.Pinhole(image_from_camera=info.intrinsics.camera_matrix, resolution=[info.width, info.height],
                             camera_xyz=rr.ViewCoordinates.RDF), static=True)
    summary["frames"][stream.role] = stream.num_frames
    summary["stream_cut"][stream.role] = stream.cut
    if stream.num_frames:
        times = stream.meta["stamp_s"] - start_s
        rec.log(f"{base}/rgb", rr.VideoStream(codec=rr.VideoCodec.H264), static=True)
        rec.send_columns(f"{base}/rgb", indexes=[rr.TimeColumn(TIME_TIMELINE, duration=times)], strict=True,
                         columns=rr.VideoStream.columns(sample=list(stream.color_packets)))
        kept = [i for i, png in enumerate(stream.depth_png) if png is not None] if depth else []
        if kept:
            rec.send_columns(f"{base}/depth", indexes=[rr.TimeColumn(TIME_TIMELINE, duration=times[kept])],
                             strict=True,
                             columns=rr.EncodedDepthImage.columns(
                                 blob=[stream.depth_png[i] for i in kept], media_type=["image/png"] * len(kept),
                                 meter=[1.0 / info.depth_scale_m] * len(kept)))
        summary["depth"][stream.role] = len(kept)
    if stream.events:
        rec.send_columns(f"{base}/events", strict=True,
                         indexes=[rr.TimeColumn(TIME_TIMELINE, duration=[t - start_s for t, _k, _d in stream.events])],
                         columns=rr.TextLog.columns(text=[f"{kind}: {data}" for _t, kind, data in stream.events],
                                                    level=[rr.TextLogLevel.WARN] * len(stream.events)))


def main(argv: Optional[Sequence[str]] = None, out=None) -> int:
    out = sys.stdout if out is None else out
    parser = argparse.ArgumentParser(prog="python -m hardware.trial_view",
                                     description="Write one real-robot trial (its record and camera streams) as one "
                                                 "rerun recording: videos, force/torque and shield state on one timeline.")
    parser.add_argument("trial", type=Path, help="the trial record (.trial); its <stem>.<role>.video files beside it")
    parser.add_argument("--out", type=Path, default=None, help="the .rrd to write (default: beside the trial)")
    parser.add_argument("--no-depth", action="store_true", help="leave the depth images out (a smaller file)")
    args = parser.parse_args(argv)
    if not args.trial.is_file():
        parser.exit(2, f"trial_view: error: {args.trial} is not a trial record file\n")
    out_path = args.out or args.trial.with_suffix(".rrd")
    try:
        summary = record_trial_view(args.trial, out_path, depth=not args.no_depth)
    except (ValueError, FileNotFoundError) as error:
        parser.exit(2, f"trial_view: error: {error}\n")
    cameras = ", ".join(f"{role} {count} frames{' (cut)' if summary['stream_cut'][role] else ''}"
                        for role, count in summary["frames"].items()) or "no camera streams"
    print(f"wrote {out_path}: {summary['samples']} samples{' (cut trial)' if summary['cut'] else ''}, {cameras}; "
          f"open it with `rerun {out_path}`", file=out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
