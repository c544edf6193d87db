"""`python -m hardware.trial_view`: a trial's record and camera streams become one rerun recording whose
videos, force/torque and shield state share one timeline; checked by reading the .rrd back with rerun's own
chunk reader (entities, row counts, every timestamp, the video samples byte for byte)."""

import numpy as np
import pyarrow as pa
import pytest

import rerun as rr  # noqa: E402  (the dev extra installs it: missing, the run fails rather than skips)

from hardware.recorder import SCHEMA, TrialRecorder  # noqa: E402
from hardware.trial_view import (FORCE_ENTITY, OUTCOME_ENTITY, SCALARS, TORQUE_ENTITY, TRIAL_EVENTS_ENTITY,  # noqa: E402
                                 main, record_trial_view)
from hardware.video import TrialCameras, VideoSettings, read_trial_cameras  # noqa: E402
from tests.camera_builders import PushCamera, make_frame  # noqa: E402

START_S = 100.0
DT_S = 0.004
SAMPLES = 250  # one second at 250 Hz


def default_row():
    return {f.name: (np.zeros(f.shape) if f.shape else (0.0 if f.dtype == "<f8" else 0 if f.dtype == "<i4" else False))
            for f in SCHEMA}


def write_trial(folder, *, close=True, depth_every=1):
    """One second of a trial with both cameras: the wrist at 30 Hz from 0.05 s before the first sample, the
    external at 15 Hz; a governor change and a vision refusal half-way."""
    wrist, external = PushCamera("wrist"), PushCamera("external")
    path = folder / "paco-000.trial"
    streams = TrialCameras(path, [wrist, external], settings=VideoSettings(queue_frames=1000, depth_every=depth_every))
    recorder = TrialRecorder(path, {"trial_id": "paco-000", "method": "paco", "cameras": streams.header_entry()})
    frames = {"wrist": [], "external": []}
    next_wrist, next_external = START_S - 0.05, START_S
    for k in range(SAMPLES):
        now = START_S + k * DT_S
        while next_wrist <= now:
            frame = make_frame(len(frames["wrist"]), role="wrist", stamp_s=next_wrist)
            wrist.push(frame)
            frames["wrist"].append(frame)
            next_wrist += 1 / 30
        while next_external <= now:
            frame = make_frame(len(frames["external"]), role="external", stamp_s=next_external)
            external.push(frame)
            frames["external"].append(frame)
            next_external += 1 / 15
        row = default_row()
        row.update(time_s=now, wrench=np.array([0.1 * k, -0.05 * k, 1.0, 0.0, 0.01, 0.0]),
                   tank_energy=10.0 - 0.01 * k, governor_mode=np.int32(1 if k >= 125 else 0), stage=np.int32(k // 100),
                   accepted=np.bool_(k % 5 == 0), insertion_depth_m=1e-5 * k)
        recorder.append(**row)
        if k == 125:
            recorder.event("vision_refused", now, reasons={"wrist": ["STALE"]})
    streams.close()
    if close:
        recorder.close({"task_success": True, "physical_success": True, "stop_reason": "inserted"})
    else:
        recorder.flush()  # a cut trial: no footer
    return path, frames


def read_rrd(path):
    entities = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        kind = "static" if chunk.is_static else "temporal"
        entities.setdefault(chunk.entity_path.lstrip("/"), {"static": [], "temporal": []})[kind].append(
            chunk.to_record_batch())
    return entities


def cells(batches, name):
    """Every row's value of one column (a duration timeline in seconds), sorted by the time timeline."""
    rows = []
    for batch in batches:
        times = batch.column("time").cast(pa.int64()).to_pylist()
        values = batch.column(name)
        if pa.types.is_duration(values.type):
            values = values.cast(pa.int64())
        rows.extend(zip(times, values.to_pylist()))
    rows.sort(key=lambda row: row[0])
    return [t / 1e9 for t, _ in rows], [v for _, v in rows]


def test_videos_force_torque_and_shield_state_share_one_timeline(tmp_path):
    trial_path, frames = write_trial(tmp_path)
    out = tmp_path / "trial.rrd"
    summary = record_trial_view(trial_path, out)
    assert summary["frames"] == {"wrist": len(frames["wrist"]), "external": len(frames["external"])}
    entities = read_rrd(out)
    expected = {FORCE_ENTITY, TORQUE_ENTITY, TRIAL_EVENTS_ENTITY, OUTCOME_ENTITY, *SCALARS,
                "cameras/wrist", "cameras/wrist/rgb", "cameras/wrist/depth",
                "cameras/external", "cameras/external/rgb", "cameras/external/depth"}
    assert expected <= set(entities), sorted(expected - set(entities))

    sample_times = START_S + DT_S * np.arange(SAMPLES) - START_S
    times, force = cells(entities[FORCE_ENTITY]["temporal"], "Scalars:scalars")
    assert len(times) == SAMPLES and np.allclose(times, sample_times, atol=1e-9)
    assert np.allclose([f[0] for f in force], 0.1 * np.arange(SAMPLES))
    times, mode = cells(entities["shield/governor_mode"]["temporal"], "Scalars:scalars")
    assert np.allclose(times, sample_times, atol=1e-9) and [m[0] for m in mode][124:127] == [0.0, 1.0, 1.0]

    streams = read_trial_cameras(trial_path)
    for role in ("wrist", "external"):
        times, samples = cells(entities[f"cameras/{role}/rgb"]["temporal"], "VideoStream:sample")
        stamps = [f.stamp_s - START_S for f in frames[role]]
        assert len(times) == len(frames[role]) and np.allclose(times, stamps, atol=1e-9), role
        assert [bytes(s[0]) for s in samples] == list(streams[role].color_packets)  # one blob a row
        depth_times, _ = cells(entities[f"cameras/{role}/depth"]["temporal"], "EncodedDepthImage:blob")
        assert np.allclose(depth_times, stamps, atol=1e-9)
        static = entities[f"cameras/{role}/rgb"]["static"][0]
        assert static.num_rows == 1  # the codec, logged once
    assert cells(entities["cameras/wrist/rgb"]["temporal"], "VideoStream:sample")[0][0] == pytest.approx(-0.05)
    times, texts = cells(entities[TRIAL_EVENTS_ENTITY]["temporal"], "TextLog:text")
    assert times == [pytest.approx(125 * DT_S)] and texts[0][0].startswith("vision_refused")


def test_a_cut_trial_still_views_and_says_it_is_cut(tmp_path, capsys):
    trial_path, _frames = write_trial(tmp_path, close=False, depth_every=3)
    out = tmp_path / "cut.rrd"
    assert main([str(trial_path), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}: {SAMPLES} samples (cut trial)" in printed
    entities = read_rrd(out)
    text = entities[OUTCOME_ENTITY]["static"][0].column("TextDocument:text").to_pylist()[0]
    text = text[0] if isinstance(text, list) else text
    assert ": cut" in text and f"after {SAMPLES} samples" in text
    _times, depth = cells(entities["cameras/wrist/depth"]["temporal"], "EncodedDepthImage:blob")
    assert len(depth) == len(range(0, 32, 3))  # every third frame kept its depth


def test_bad_arguments_are_named(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path / "missing.trial")])
    assert exit_info.value.code == 2 and "is not a trial record file" in capsys.readouterr().err
    trial_path, _ = write_trial(tmp_path)
    with pytest.raises(SystemExit):
        main([str(trial_path), "--out", str(tmp_path / "x.mp4")])
    assert "--out must be a .rrd file" in capsys.readouterr().err
