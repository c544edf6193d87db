"""The rerun recording of one trial: written without a viewer, read back with rerun's own chunk reader.

One real trial (the nominal source on an easy sampled instance, through `experiments.view_trial`, compiled
once for the module) is recorded; the file must hold the instance's geometry as static boxes, one body
transform and one row of every time series per sample the trial took, with the recorded values, the
outcome, and either camera frames at 10 Hz or a logged reason why none were rendered.
"""

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import jax
import mujoco
import numpy as np
import pyarrow as pa
import pytest
import rerun as rr

from envs.insertion import c_model_with_params
from envs.recording import (CAMERA_EVENTS_ENTITY, FORCE_ENTITY, GOVERNOR_EVENTS_ENTITY, OUTCOME_ENTITY, SIGNALS,
                            RecordingOptions, body_entity, geom_entity, gl_unavailable_reason, governor_changes,
                            record_trial, scene_boxes, trial_length)
from experiments import view_trial
from paco_jax.config import GovernorMode

NUM_STEPS = 300  # the easy nominal trial inserts in about 250 samples: the recording must stop there
REPO = Path(__file__).resolve().parents[1]


def mujoco_body(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)


def read_rrd(path):
    """entity path -> {"static": [record batches], "temporal": [record batches]}."""
    entities = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        kind = "static" if chunk.is_static else "temporal"
        entities.setdefault(chunk.entity_path.lstrip("/"), {"static": [], "temporal": []})[kind].append(
            chunk.to_record_batch())
    return entities


def rows(batches):
    return sum(b.num_rows for b in batches)


def column(batches, name):
    """(sample index, values) of one component or timeline over every row, in sample order; a row's values
    are flattened (a transform's one translation is 3 numbers); a duration timeline comes in nanoseconds."""
    def cells(batch):
        array = batch.column(name)
        if pa.types.is_duration(array.type):
            array = array.cast(pa.int64())
        return array.to_pylist()

    pairs = [(s, v) for b in batches for s, v in zip(b.column("sample").to_pylist(), cells(b))]
    pairs.sort(key=lambda p: p[0])
    return np.asarray([s for s, _ in pairs]), np.asarray([np.ravel(v) for _, v in pairs], float)


def first_text(batches, name):
    """The first instance of a text component in every row."""
    return [row[0] if isinstance(row, list) else row for b in batches for row in b.column(name).to_pylist()]


@pytest.fixture(scope="module")
def trial():
    return view_trial.run_trial("easy", seed=0, num_steps=NUM_STEPS)


@pytest.fixture(scope="module")
def recorded(trial, tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "trial.rrd"
    summary = record_trial(path, trial.env, trial.params, trial.records, trial.outcome)
    return summary, read_rrd(path)


def test_recording_stops_at_the_sample_the_trial_ended(trial, recorded):
    summary, _ = recorded
    assert bool(trial.outcome.success)
    assert summary.num_samples == int(trial.outcome.steps) < NUM_STEPS


def test_trial_length_counts_samples_up_to_the_first_done():
    assert trial_length([False, False, True, True, True]) == 3
    assert trial_length([True]) == 1
    assert trial_length([False] * 4) == 4
    with pytest.raises(ValueError, match="records.done"):
        trial_length([])


def test_every_geom_of_the_instance_is_a_static_box_with_its_own_size(trial, recorded):
    _, entities = recorded
    model = c_model_with_params(trial.env, trial.params)
    boxes = scene_boxes(model)
    assert len(boxes) == model.ngeom
    for box in boxes:
        entity = entities[geom_entity(model, box)]
        assert rows(entity["static"]) == 1 and rows(entity["temporal"]) == 0
        half = np.ravel(entity["static"][0].column("Boxes3D:half_sizes").to_pylist()[0])
        np.testing.assert_allclose(half, box.half_size, rtol=1e-6)
    # the instance's clearance reached the file: the +x lower wall starts at the sampled hole half width
    wall = next(b for b in boxes if b.name == "port0_g0")
    hole_half = float(trial.params.hole_half[0, 0])
    np.testing.assert_allclose(wall.center[0] - wall.half_size[0], hole_half, atol=1e-7)


def _quat_mul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def _hinge_chain_xyzw(angles):
    """The carrier's rotation from its x, y, z hinges in MJCF order (each about the already rotated axis)."""
    q = np.array([1.0, 0, 0, 0])
    for axis, angle in enumerate(angles):
        step = np.zeros(4)
        step[0], step[1 + axis] = np.cos(angle / 2), np.sin(angle / 2)
        q = _quat_mul(q, step)
    return np.roll(q, -1)


def test_body_transforms_have_one_row_per_sample_and_follow_the_simulated_joints(trial, recorded):
    summary, entities = recorded
    n = summary.num_samples
    model = c_model_with_params(trial.env, trial.params)
    pose = np.asarray(trial.records.pose, float)[:n]
    for body in range(1, model.nbody):
        entity = entities[body_entity(model, body)]
        assert rows(entity["temporal"]) == n
        samples, _ = column(entity["temporal"], "Transform3D:translation")
        np.testing.assert_array_equal(samples, np.arange(n))
    for name in ("world/carrier", "world/connector"):  # the connector is welded at the carrier's origin (the tip)
        _, translation = column(entities[name]["temporal"], "Transform3D:translation")
        _, quaternion = column(entities[name]["temporal"], "Transform3D:quaternion")
        np.testing.assert_allclose(translation, pose[:, :3], atol=1e-7)
        for k in (0, n // 2, n - 1):  # rerun stores quaternions in float32
            expected = _hinge_chain_xyzw(pose[k, 3:])
            np.testing.assert_allclose(quaternion[k] * np.sign(np.dot(quaternion[k], expected)), expected, atol=1e-7)
    # MuJoCo's xpos after a step is the kinematics of the qpos before the last integration, so the simulator's
    # own carrier position is the recorded one moved back by one physics step of the final velocity.
    data = jax.tree.map(np.asarray, trial.final_state.data)
    _, translation = column(entities["world/carrier"]["temporal"], "Transform3D:translation")
    carrier = mujoco_body(model, "carrier")
    np.testing.assert_allclose(translation[-1] - model.opt.timestep * data.qvel[:3], data.xpos[carrier], atol=2e-7)
    for body in np.nonzero(model.body_mocapid >= 0)[0]:  # every port slot and the collider, where they ended
        _, port = column(entities[body_entity(model, body)]["temporal"], "Transform3D:translation")
        np.testing.assert_allclose(port[-1], data.mocap_pos[model.body_mocapid[body]], atol=1e-7)


def test_every_signal_has_one_row_per_sample_holding_the_recorded_values(trial, recorded):
    summary, entities = recorded
    n = summary.num_samples
    for path in SIGNALS:
        assert rows(entities[path]["temporal"]) == n, path
        assert rows(entities[path]["static"]) == 1, path  # the series' name
    assert {"signals/wrench/fx", "signals/wrench/tz", "signals/theta/stiffness/x", "signals/theta/damping/rz",
            "signals/tank_energy", "signals/beta", "signals/margin_min", "signals/governor_mode"} <= set(SIGNALS)
    shield = jax.tree.map(np.asarray, trial.records.shield)
    expected = {"signals/tank_energy": shield.tank_energy, "signals/beta": shield.beta,
                "signals/margin_min": shield.margin_min, "signals/governor_mode": shield.governor_mode,
                "signals/wrench/fz": np.asarray(trial.records.wrench)[:, 2],
                "signals/theta/stiffness/x": shield.theta.stiffness[:, 0],
                "signals/stage": shield.stage}
    for path, values in expected.items():
        samples, logged = column(entities[path]["temporal"], "Scalars:scalars")
        np.testing.assert_array_equal(samples, np.arange(n))
        np.testing.assert_allclose(logged[:, 0], np.asarray(values, float)[:n], rtol=1e-7, err_msg=path)
    _, times = column(entities["signals/beta"]["temporal"], "time")
    np.testing.assert_allclose(times[:, 0] / 1e9, (np.arange(n) + 1) * trial.env.config.control_dt_s, atol=1e-6)
    assert rows(entities[FORCE_ENTITY]["temporal"]) == n


def test_governor_text_log_and_outcome_document_are_written(trial, recorded):
    summary, entities = recorded
    modes = np.asarray(trial.records.shield.governor_mode)[:summary.num_samples]
    assert rows(entities[GOVERNOR_EVENTS_ENTITY]["temporal"]) == 1 + int(np.count_nonzero(np.diff(modes)))
    text, = first_text(entities[OUTCOME_ENTITY]["static"], "TextDocument:text")
    assert "| success | True |" in text and "| failure | NONE |" in text


def test_governor_changes_mark_the_first_sample_and_every_mode_change():
    safe, soft, retreat = int(GovernorMode.SAFE), int(GovernorMode.SOFT), int(GovernorMode.RETREAT)
    indices, texts, levels = governor_changes([safe, safe, soft, soft, retreat, safe], [0, 0, 1, 1, 16, 0])
    assert indices.tolist() == [0, 2, 4, 5]
    assert texts[1] == "governor SOFT (events: SOFT_FORCE)" and texts[2] == "governor RETREAT (events: FORCE_IMPULSE)"
    assert levels[0] == rr.TextLogLevel.INFO and levels[2] == rr.TextLogLevel.WARN


def test_both_jax_camera_views_at_10_hz_with_colour_and_depth(recorded):
    """The default renderer is the environment's own camera: always there, both views, every 25 samples."""
    summary, entities = recorded
    assert summary.camera_skipped is None
    assert summary.camera_frames == len(range(0, summary.num_samples, 25))
    for base in ("world/cameras/overview", "cameras/wrist"):
        for kind in ("image", "depth"):
            assert rows(entities[f"{base}/{kind}"]["temporal"]) == summary.camera_frames
        logged_at, _ = column(entities[f"{base}/image"]["temporal"], "sample")
        assert logged_at.tolist() == list(range(0, summary.num_samples, 25))


def test_mujoco_gl_camera_frames_at_10_hz_or_a_logged_reason(trial, tmp_path):
    path = tmp_path / "gl.rrd"
    summary = record_trial(path, trial.env, trial.params, trial.records, trial.outcome,
                           options=RecordingOptions(renderer="mujoco"))
    entities = read_rrd(path)
    if summary.camera_skipped is None:
        assert summary.camera_frames == len(range(0, summary.num_samples, 25))
        assert rows(entities["world/cameras/overview/image"]["temporal"]) == summary.camera_frames
    else:
        assert "world/cameras/overview/image" not in entities
        text = first_text(entities[CAMERA_EVENTS_ENTITY]["temporal"], "TextLog:text")
        assert text == [f"camera skipped: {summary.camera_skipped}"]


def test_a_renderer_that_cannot_start_is_skipped_with_its_reason_and_the_rest_is_recorded(trial, tmp_path):
    def no_gl(model, height, width):
        raise RuntimeError("no OpenGL context in this process")

    summary = record_trial(tmp_path / "t.rrd", trial.env, trial.params, trial.records, trial.outcome,
                           options=RecordingOptions(renderer="mujoco"), renderer_factory=no_gl)
    entities = read_rrd(tmp_path / "t.rrd")
    assert summary.camera_frames == 0
    assert summary.camera_skipped == "RuntimeError: no OpenGL context in this process"
    text = first_text(entities[CAMERA_EVENTS_ENTITY]["temporal"], "TextLog:text")
    assert text == ["camera skipped: RuntimeError: no OpenGL context in this process"]
    assert all(rows(entities[path]["temporal"]) == summary.num_samples for path in SIGNALS)


def test_gl_is_reported_unavailable_only_for_glfw_without_a_display_on_linux():
    assert "no display" in gl_unavailable_reason({}, "linux")
    assert "no display" in gl_unavailable_reason({"MUJOCO_GL": "glfw"}, "linux")
    assert gl_unavailable_reason({"MUJOCO_GL": "egl"}, "linux") is None
    assert gl_unavailable_reason({"MUJOCO_GL": "osmesa"}, "linux") is None
    assert gl_unavailable_reason({"DISPLAY": ":0"}, "linux") is None
    assert gl_unavailable_reason({}, "darwin") is None


RENDER_SCRIPT = """
import json, pickle, sys
from envs.insertion import InsertionEnv
from envs.recording import RecordingOptions, record_trial
params, records, outcome = pickle.load(open(sys.argv[1], "rb"))
summary = record_trial(sys.argv[2], InsertionEnv(), params, records, outcome,
                       options=RecordingOptions(renderer="mujoco"))
print(json.dumps({"skipped": summary.camera_skipped, "frames": summary.camera_frames,
                  "samples": summary.num_samples}))
"""


def test_egl_renders_overview_frames_at_10_hz_where_egl_exists(trial, tmp_path):
    """MuJoCo picks its GL backend at import, so EGL is tried in a fresh interpreter on the same records."""
    as_numpy = lambda tree: jax.tree.map(np.asarray, tree)  # noqa: E731
    with open(tmp_path / "trial.pkl", "wb") as f:
        pickle.dump((as_numpy(trial.params), as_numpy(trial.records), as_numpy(trial.outcome)), f)
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", RENDER_SCRIPT, str(tmp_path / "trial.pkl"), str(tmp_path / "c.rrd")],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if result["skipped"]:
        pytest.skip(f"no EGL here: {result['skipped']}")
    every = 25  # 10 Hz at the 250 Hz control rate
    entities = read_rrd(tmp_path / "c.rrd")
    images = entities["world/cameras/overview/image"]["temporal"]
    assert result["frames"] == rows(images) == len(range(0, result["samples"], every))
    logged_at, _ = column(images, "sample")
    assert logged_at.tolist() == list(range(0, result["samples"], every))
    fmt = images[0].column("Image:format").to_pylist()[0][0]
    assert (fmt["width"], fmt["height"]) == (RecordingOptions().width, RecordingOptions().height)
    assert rows(entities["world/cameras/overview"]["static"]) == 2  # its pose and its pinhole


def test_record_trial_refuses_a_batch(trial, tmp_path):
    batched = jax.tree.map(lambda a: np.stack([a, a]), trial.params)
    with pytest.raises(ValueError, match="params must be one instance"):
        record_trial(tmp_path / "b.rrd", trial.env, batched, trial.records)


def test_cli_writes_a_recording_and_prints_the_path_when_no_viewer_can_open(trial, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(view_trial, "viewer_command", lambda path: None)  # never start a viewer from a test
    out = tmp_path / "cli.rrd"
    assert view_trial.main(["--out", str(out), "--seed", "0", "--num-steps", str(NUM_STEPS), "--open"]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}" in printed and "no rerun viewer can start here" in printed
    entities = read_rrd(out)
    assert rows(entities["signals/tank_energy"]["temporal"]) == int(trial.outcome.steps)


def test_viewer_opens_only_with_a_rerun_binary_and_a_display(tmp_path):
    no_binary = lambda name: None  # noqa: E731
    has_binary = lambda name: "/usr/bin/rerun"  # noqa: E731
    beside = str(tmp_path / "python")
    assert view_trial.viewer_command("t.rrd", which=no_binary, environ={"DISPLAY": ":0"}, platform="linux",
                                     executable=beside) is None
    assert view_trial.viewer_command("t.rrd", which=has_binary, environ={}, platform="linux") is None
    assert view_trial.viewer_command("t.rrd", which=has_binary, environ={"DISPLAY": ":0"},
                                     platform="linux") == ["/usr/bin/rerun", "t.rrd"]
    assert view_trial.viewer_command("t.rrd", which=has_binary, environ={}, platform="darwin") == ["/usr/bin/rerun",
                                                                                                  "t.rrd"]


def test_cli_rejects_an_output_that_is_not_rrd(tmp_path):
    with pytest.raises(SystemExit):
        view_trial.main(["--out", str(tmp_path / "trial.txt")])
    with pytest.raises(SystemExit):
        view_trial.main(["--out", str(tmp_path / "x.rrd"), "--seed", "-1"])
