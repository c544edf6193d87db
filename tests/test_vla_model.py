"""The learned proposal model (proposals/vla): its output contract, the data contract's errors, the JAX port
against torch, the source (never privileged, abstaining), the geometry its slot pixels come from, and a real
learning test: the tiny preset trained on SYNTHETIC shards beats chance clearly on held-out instances."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import torch

from envs.camera import SensedFrame, Views
from envs.interface import for_source
from envs.scene import SceneConfig, build_mjcf
from paco_jax.config import ShieldConfig
from paco_jax.constants import SOURCE_IDS
from paco_jax.observation import Observation, TaskTruth
from paco_jax.types import Schedule
from proposals import make_source
from proposals.vla import evaluate as evaluate_module
from proposals.vla import train as train_module
from proposals.vla.checkpoint import MAX_CHECKPOINT_BYTES, REQUIRED_METADATA, read_metadata
from proposals.vla.config import NUM_STAGES, VOCABULARY_SIZE, preset
from proposals.vla.data import (INPUT_FIELDS, LABEL_FIELDS, DataError, Resolution, load_dataset, read_manifest,
                                validate_arrays, write_manifest, write_shard)
from proposals.vla.geometry import (carrier_rotation, geometry_from_dict, pixel_rays, project, slot_pixels,
                                    wrist_camera_pose)
from proposals.vla.jax_model import apply, params_from_torch
from proposals.vla.model import OUTPUT_FIELDS, ProposalModel, load_model, to_torch_inputs
from proposals.vla.source import inputs_from_observation, vla_proposal_fn
from proposals.vla.synthetic import synthetic_arrays, synthetic_camera_geometry, synthetic_shards

RESOLUTION = Resolution((32, 32), (32, 32))
CONFIG = ShieldConfig()


@pytest.fixture(scope="module")
def rows():
    """16 synthetic rows (inputs and labels)."""
    return synthetic_arrays(16, 7, RESOLUTION)


@pytest.fixture(scope="module")
def synthetic_dir(tmp_path_factory):
    return synthetic_shards(tmp_path_factory.mktemp("vla-synthetic"), 2400, 0, rows_per_shard=800)


@pytest.fixture(scope="module")
def trained(synthetic_dir, tmp_path_factory):
    """The tiny preset trained on the synthetic shards (seeded, one CPU thread: deterministic)."""
    out = tmp_path_factory.mktemp("vla-run")
    result = train_module.train(synthetic_dir, out, "tiny", seed=2026, threads=1, progress=False)
    return result, Path(result["checkpoint"])


def _torch_outputs(model, arrays):
    with torch.no_grad():
        return {k: v.numpy() for k, v in model(to_torch_inputs({f: arrays[f] for f in INPUT_FIELDS}, "cpu")).items()}


def _assert_close(reference: dict, other: dict, rtol=1e-4):
    for name in OUTPUT_FIELDS:
        a, b = np.asarray(reference[name]), np.asarray(other[name])
        assert a.shape == b.shape and b.dtype == np.float32, name
        assert np.array_equal(np.isfinite(a), np.isfinite(b)) and np.array_equal(a[~np.isfinite(a)], b[~np.isfinite(b)])
        finite = np.isfinite(a)
        scale = max(1e-6 if name == "shift" else 1.0, float(np.abs(a[finite]).max()))
        assert np.abs(a[finite] - b[finite]).max() <= rtol * scale, (name, np.abs(a[finite] - b[finite]).max(), scale)


# ------------------------------------------------------------------------------------------------- the model


def test_outputs_have_the_contract_shapes_and_absent_slots_are_masked(rows):
    """Every output has its documented shape and float32 dtype; absent slots' binding logits are -inf and
    present ones finite, and so is everything else."""
    torch.manual_seed(0)
    model = ProposalModel(preset("tiny")[0]).eval()
    out = _torch_outputs(model, rows)
    n = len(rows["wrench"])
    shapes = {"binding_logits": (n, 6), "regime_logits": (n, 3), "stage_logits": (n, NUM_STAGES),
              "recovery_logit": (n,), "valid_logit": (n,), "shift": (n, 3)}
    assert set(out) == set(OUTPUT_FIELDS) == set(shapes)
    for name, shape in shapes.items():
        assert out[name].shape == shape and out[name].dtype == np.float32, name
    present = rows["port_present"]
    assert not present.all() and np.all(out["binding_logits"][~present] == -np.inf)
    assert np.all(np.isfinite(out["binding_logits"][present]))
    for name in OUTPUT_FIELDS[1:]:
        assert np.all(np.isfinite(out[name])), name


def test_permuting_the_slots_permutes_the_binding_and_changes_nothing_else(rows):
    """Slot indices carry no meaning: relabelling the slots (pixels, presence, believed ports, committed
    binding) permutes the binding logits and leaves every other output as it was."""
    torch.manual_seed(1)
    model = ProposalModel(preset("tiny")[0]).eval()
    permutation = np.array([3, 5, 0, 1, 4, 2])  # new slot j is old slot permutation[j]
    moved = dict(rows)
    for name in ("overview_slot_pixels", "wrist_slot_pixels", "port_present", "believed_ports"):
        moved[name] = rows[name][:, permutation]
    inverse = np.argsort(permutation)
    moved["binding"] = np.where(rows["binding"] >= 0, inverse[np.maximum(rows["binding"], 0)], -1).astype(np.int32)
    before, after = _torch_outputs(model, rows), _torch_outputs(model, moved)
    _assert_close({**before, "binding_logits": before["binding_logits"][:, permutation]}, after, rtol=1e-5)


def test_the_gpu_preset_fits_a_committed_checkpoint():
    """The largest preset stays under the 10 MB checkpoint limit in float32."""
    model = ProposalModel(preset("gpu")[0])
    assert sum(p.numel() for p in model.parameters()) * 4 < MAX_CHECKPOINT_BYTES


# ------------------------------------------------------------------------------------------- the data contract


def test_synthetic_rows_satisfy_the_contract(rows):
    """The synthetic generator writes exactly the contract (validation passes, labels in range)."""
    assert validate_arrays(rows, RESOLUTION) == 16
    assert set(rows) == set(INPUT_FIELDS) | set(LABEL_FIELDS) | {"split", "instance"}


def _target_an_absent_slot(arrays):
    row = int(np.flatnonzero(arrays["valid"] & ~arrays["port_present"].all(axis=1))[0])
    arrays["target_slot"][row] = np.flatnonzero(~arrays["port_present"][row])[0]


@pytest.mark.parametrize("change, message", [
    (lambda a: a.pop("wrench"), r"missing field\(s\) \['wrench'\]"),
    (lambda a: a.update(extra=np.zeros(16)), r"unexpected field\(s\) \['extra'\]"),
    (lambda a: a.update(overview_rgb=a["overview_rgb"].astype(np.float32)),
     r"field 'overview_rgb' must be uint8 of shape \(N, 32, 32, 3\), got float32"),
    (lambda a: a.update(wrist_depth=a["wrist_depth"][:, :16]),
     r"field 'wrist_depth' must be float32 of shape \(N, 32, 32\), got float32 of shape \(16, 16, 32\)"),
    (lambda a: a.update(stage=a["stage"].astype(np.int64)), r"field 'stage' must be int32 of shape \(N\)"),
    (lambda a: a.update(shift=a["shift"][:8]), r"field 'shift' has 8 rows, the others 16"),
    (lambda a: a["believed_ports"].__setitem__((0, 0, 0), np.nan), r"'believed_ports' must be finite; row 0"),
    (lambda a: a["target_slot"].__setitem__(np.flatnonzero(a["valid"])[0], -1),
     r"'target_slot' must be a slot in \[0, 6\) where valid"),
    (lambda a: _target_an_absent_slot(a), r"'target_slot' must be a present slot"),
    (lambda a: a["next_stage"].__setitem__(0, NUM_STAGES), r"'next_stage' must be in \[0, 4\)"),
    (lambda a: a["instruction_tokens"].__setitem__((0, 0), VOCABULARY_SIZE), r"'instruction_tokens' must be word ids"),
    (lambda a: a.update(split=np.full(16, "holdout")), r"'split' holds unknown names \['holdout'\]"),
    (lambda a: a.update(instance=a["instance"].astype(np.int32)), r"'instance' must be int64"),
])
def test_validation_names_the_field_and_what_it_expected(rows, change, message):
    """A shard that breaks the contract fails with an error naming the field and the expected dtype/shape."""
    arrays = {name: np.array(value) for name, value in rows.items()}
    change(arrays)
    with pytest.raises(DataError, match=message):
        validate_arrays(arrays, RESOLUTION, where="shard-x.npz")


def test_a_data_folder_must_agree_with_its_manifest(rows, tmp_path):
    """Shards on disk must be the manifest's, with its digests, and an instance must not straddle splits."""
    entry = write_shard(tmp_path / "a.npz", rows, RESOLUTION)
    write_manifest(tmp_path, [entry], RESOLUTION, {"train": 16}, synthetic=True, source="test")
    assert len(load_dataset(tmp_path)) == 16
    (tmp_path / "stray.npz").write_bytes(b"")
    with pytest.raises(DataError, match=r"the folder has \['stray.npz'\] that the manifest does not list"):
        read_manifest(tmp_path)
    (tmp_path / "stray.npz").unlink()
    split, instance = rows["split"].copy(), rows["instance"].copy()
    split[0], instance[1] = "val", instance[0]  # instance 0: one val row, one train row
    other = write_shard(tmp_path / "b.npz", {**rows, "split": split, "instance": instance}, RESOLUTION)
    (tmp_path / "a.npz").unlink()
    write_manifest(tmp_path, [other], RESOLUTION, {"train": 15, "val": 1}, synthetic=True, source="test")
    with pytest.raises(DataError, match="instance 0 has rows in more than one split"):
        load_dataset(tmp_path)
    with open(tmp_path / "b.npz", "ab") as handle:
        handle.write(b"x")
    with pytest.raises(DataError, match="sha256 .* differs from the manifest's"):
        load_dataset(tmp_path)


# ------------------------------------------------------------------------------------------------- JAX port


def test_the_jax_forward_matches_torch_on_random_inputs():
    """Random weights and random inputs (noise images, slot pixels in and out of the images, padded random
    tokens, every stage and binding): the JAX port gives torch's outputs within 1e-4 relative, under jit and
    under vmap."""
    rng = np.random.default_rng(3)
    torch.manual_seed(3)
    config = preset("tiny")[0]
    model = ProposalModel(config).eval()
    with torch.no_grad():  # non-trivial token tables (they start near zero)
        for name in ("position", "types"):
            getattr(model, name).normal_(0, 0.5)
    n = 6
    lengths = rng.integers(1, 37, n)
    arrays = {
        "overview_rgb": rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8),
        "overview_depth": rng.uniform(0.05, 2.0, (n, 32, 32)).astype(np.float32),
        "wrist_rgb": rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8),
        "wrist_depth": rng.uniform(0.01, 2.0, (n, 32, 32)).astype(np.float32),
        "overview_slot_pixels": rng.uniform(-8, 40, (n, 6, 2)).astype(np.float32),
        "wrist_slot_pixels": rng.uniform(-8, 40, (n, 6, 2)).astype(np.float32),
        "port_present": rng.random((n, 6)) < 0.6, "believed_ports": rng.normal(0, 0.05, (n, 6, 3)).astype(np.float32),
        "instruction_tokens": np.where(np.arange(36) < lengths[:, None], rng.integers(1, VOCABULARY_SIZE, (n, 36)),
                                       0).astype(np.int32),
        "instruction_embedding": rng.normal(0, 0.05, (n, 384)).astype(np.float32),
        "wrench": rng.normal(0, 5, (n, 6)).astype(np.float32), "pose": rng.normal(0, 0.02, (n, 6)).astype(np.float32),
        "stage": rng.integers(0, NUM_STAGES, n).astype(np.int32), "binding": rng.integers(-1, 6, n).astype(np.int32),
        "goal_reached": rng.random(n) < 0.5,
        "frames_age_s": rng.uniform(0, 0.3, n).astype(np.float32),
    }
    arrays["port_present"][:, 0] = True
    reference = _torch_outputs(model, arrays)
    params = params_from_torch(model.state_dict())
    jitted = jax.jit(apply, static_argnames="config")(params, arrays, config=config)
    _assert_close(reference, jitted)
    singles = jax.vmap(lambda row: apply(params, jax.tree.map(lambda x: x[None], row), config))(arrays)
    _assert_close(reference, {k: np.asarray(v)[:, 0] for k, v in singles.items()})


def test_the_jax_forward_matches_torch_on_the_trained_checkpoint(trained, synthetic_dir):
    """The trained tiny checkpoint, held-out synthetic rows: JAX and torch agree within 1e-4 relative and
    bind the same slot on every row."""
    model = load_model(trained[1])
    dataset = load_dataset(synthetic_dir)
    arrays = dataset.take(dataset.indices("val")[:64], INPUT_FIELDS)
    reference = _torch_outputs(model, arrays)
    ported = jax.jit(apply, static_argnames="config")(params_from_torch(model.state_dict()), arrays,
                                                      config=model.config)
    _assert_close(reference, ported)
    assert np.array_equal(reference["binding_logits"].argmax(-1), np.asarray(ported["binding_logits"]).argmax(-1))


# ------------------------------------------------------------------------------------------------- learning


def test_the_tiny_preset_learns_the_synthetic_task_and_beats_chance_on_held_out_instances(trained, synthetic_dir):
    """A real learning test: trained from scratch for 400 steps of 32 rows (112 s measured on one thread of
    this 2-core VM at load average ~13; no timing is asserted here), the tiny model binds the instructed port on held-out
    synthetic instances (colour, shape and relational references to 2-6 shuffled ports) far above chance,
    tells the regime and the next stage, and abstains more often than not where the instruction is invalid."""
    result, checkpoint = trained
    metrics = evaluate_module.evaluate(checkpoint, synthetic_dir, "val")
    assert metrics["rows"] == 480 and metrics["same_data"] and metrics["synthetic_data"]
    assert metrics["binding_chance"] <= 0.5
    assert metrics["binding_accuracy"] > 0.8, metrics
    assert metrics["regime_accuracy"] > 0.6, metrics  # chance 1/3
    assert metrics["stage_accuracy"] > 0.9, metrics
    assert metrics["abstain_recall"] > 0.5 and metrics["abstain_precision"] > 0.5, metrics
    assert metrics["shift_error_mm_mean"] < metrics["shift_error_mm_zero_mean"], metrics


def test_a_checkpoint_records_its_provenance_and_the_cli_writes_curves(trained, synthetic_dir, tmp_path, capsys):
    """The checkpoint's header holds config, data digest, git revision, training time, machine and camera
    geometry and it is under 10 MB; the train CLI writes checkpoint, CSV and PNG curves; the evaluate CLI
    writes its JSON."""
    metadata = read_metadata(trained[1])
    for key in REQUIRED_METADATA + ("camera_geometry", "settings", "seed"):
        assert metadata.get(key), key
    assert metadata["data_digest"] == load_dataset(synthetic_dir).digest
    assert json.loads(metadata["synthetic_data"]) is True
    assert trained[1].stat().st_size < MAX_CHECKPOINT_BYTES
    out = tmp_path / "run"
    assert train_module.main(["--data", str(synthetic_dir), "--out", str(out), "--config", "tiny", "--steps", "3",
                              "--threads", "1"]) == 0
    for name in ("model.safetensors", "loss_curves.csv", "loss_curves.png", "metrics.json"):
        assert (out / name).stat().st_size > 0, name
    assert "val_binding_accuracy" in (out / "loss_curves.csv").read_text().splitlines()[0]
    capsys.readouterr()
    assert evaluate_module.main(["--checkpoint", str(out / "model.safetensors"), "--data", str(synthetic_dir),
                                 "--split", "val", "--json", str(tmp_path / "eval.json")]) == 0
    assert json.loads((tmp_path / "eval.json").read_text())["splits"]["val"]["all"]["rows"] == 480


# --------------------------------------------------------------------------------------------------- source


def _observation(arrays: dict, row: int, time_s=1.0) -> Observation:
    """The sensed Observation of one synthetic row (truth None: what the runner gives a non-oracle)."""
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    pose = arrays["pose"][row]
    frames = Views(*(SensedFrame(jnp.asarray(arrays[f"{camera}_rgb"][row]), f32(arrays[f"{camera}_depth"][row]))
                     for camera in ("overview", "wrist")))
    theta = Schedule(f32(np.ones(6)), f32(np.full(6, 50.0)), f32(np.full(6, 500.0)))
    return Observation(
        time_s=f32(time_s), dt_s=f32(0.004), wrench=f32(arrays["wrench"][row]), wrench_stamp_s=f32(time_s),
        pose=f32(pose), reference=f32(np.zeros(6)), port_position=f32(np.zeros(6)), port_velocity=f32(np.zeros(6)),
        theta=theta, stage=jnp.int32(arrays["stage"][row]), binding=jnp.int32(arrays["binding"][row]),
        goal_reached=jnp.asarray(arrays["goal_reached"][row]), depth_estimate=f32(0.0), governor_mode=jnp.int32(0), tank_energy=f32(10.0),
        believed_ports=f32(arrays["believed_ports"][row] + pose[None, :3]),
        port_present=jnp.asarray(arrays["port_present"][row]), program_target=jnp.int32(-1),
        context_id=jnp.int32(0), truth=None, frames=frames, frames_time_s=f32(time_s - arrays["frames_age_s"][row]),
        instruction_tokens=jnp.asarray(arrays["instruction_tokens"][row]),
        instruction_embedding=f32(arrays["instruction_embedding"][row]))


def test_the_observation_adapter_rebuilds_the_rows_inputs(rows):
    """From a sensed observation (world believed ports, frames pytree, tip pose) the adapter rebuilds the
    row's model inputs: slot pixels projected with the nominal cameras agree with the data's."""
    geometry = synthetic_camera_geometry(RESOLUTION)
    for row in range(4):
        inputs = jax.jit(lambda obs: inputs_from_observation(obs, geometry))(_observation(rows, row))
        for name in INPUT_FIELDS:
            np.testing.assert_allclose(np.asarray(inputs[name][0], np.float64), np.asarray(rows[name][row], np.float64),
                                       atol=2e-3 if "pixels" in name else 1e-6, err_msg=name)
            assert inputs[name].dtype == rows[name].dtype, name


def test_the_source_runs_without_truth_and_abstains_where_the_model_says_invalid(trained, synthetic_dir):
    """The vla source is not privileged, runs jitted on observations whose truth is None, proposes the model's
    binding with its source id and the regime's schedule, and sends a missing proposal exactly where the
    validity probability is below 0.5; the policy-rate service delivers it after its latency."""
    _, checkpoint = trained
    dataset = load_dataset(synthetic_dir)
    rows = dataset.indices("val")[:24]
    arrays = {name: dataset.arrays[name][rows] for name in INPUT_FIELDS}
    model = load_model(checkpoint)
    reference = _torch_outputs(model, arrays)
    metadata = read_metadata(checkpoint)
    geometry = geometry_from_dict(json.loads(metadata["camera_geometry"]))
    propose = jax.jit(vla_proposal_fn(params_from_torch(model.state_dict()), model.config, geometry))
    acts = reference["valid_logit"] > 0
    assert acts.any() and not acts.all()
    for index in range(len(rows)):
        proposal = propose(_observation(arrays, index))
        assert bool(proposal.present) == bool(acts[index])
        if acts[index]:
            assert int(proposal.binding) == int(reference["binding_logits"][index].argmax())
            assert int(proposal.source_id) == SOURCE_IDS["paco-vla"]
            np.testing.assert_allclose(np.asarray(proposal.target_offset), reference["shift"][index], atol=1e-6)
        else:
            assert int(proposal.source_id) == -1 and not bool(proposal.binding_valid)

    source = make_source("paco-vla", CONFIG, checkpoint_path=checkpoint)
    assert source.name == "paco-vla" and not source.privileged
    truth = TaskTruth(target_port=jnp.int32(0), material=jnp.int32(0), force_limit_n=jnp.float32(6.5),
                      port_positions=jnp.zeros((6, 3)))
    acting = int(np.flatnonzero(acts)[0])
    obs = for_source(source, _observation(arrays, acting)._replace(truth=truth))
    assert obs.truth is None
    state = jax.jit(source.init)(obs, None)
    step = jax.jit(source.propose)
    delivered = []
    for k in range(5):  # 250 Hz samples; the reply (latency 10 ms) arrives on the third
        out, state = step(obs._replace(time_s=jnp.float32(1.0 + 0.004 * k)), jax.random.key(k), state)
        delivered.append(bool(out.present))
    assert delivered == [False, False, False, True, False]
    with pytest.raises(FileNotFoundError, match="proposals.vla.train"):
        make_source("paco-vla", CONFIG, checkpoint_path=trained[1].parent / "missing.safetensors")


def test_the_source_refuses_frames_of_the_wrong_size(trained, rows):
    """Frames of another resolution than the checkpoint's are an error at trace time, naming the view."""
    model = load_model(trained[1])
    geometry = synthetic_camera_geometry(RESOLUTION)
    propose = vla_proposal_fn(params_from_torch(model.state_dict()), model.config, geometry)
    obs = _observation(rows, 0)
    small = obs.frames.wrist._replace(rgb=obs.frames.wrist.rgb[:16])
    with pytest.raises(ValueError, match=r"frames.wrist: rgb must be uint8 \(32, 32, 3\)"):
        propose(obs._replace(frames=obs.frames._replace(wrist=small)))
    with pytest.raises(ValueError, match="needs camera frames"):
        propose(obs._replace(frames=None))


# ------------------------------------------------------------------------------------------------- geometry


def test_projection_and_pixel_rays_are_inverse():
    """A point at depth t on pixel (c, r)'s ray projects to (c + 0.5, r + 0.5), for both synthetic cameras
    at a tilted carrier pose, in numpy and in JAX (envs.camera's conventions)."""
    geometry = synthetic_camera_geometry(Resolution((24, 32), (16, 20)))
    pose = np.array([0.01, -0.02, 0.03, 0.05, -0.03, 0.2])
    wrist_position, wrist_xmat = wrist_camera_pose(geometry.wrist, pose)
    for camera, position, xmat in ((geometry.overview, geometry.overview.position, geometry.overview.xmat),
                                   (geometry.wrist, wrist_position, wrist_xmat)):
        rays = pixel_rays(camera, xmat)
        assert rays.shape == (camera.height, camera.width, 3)
        points = position + 0.3 * rays.reshape(-1, 3)
        expected = np.stack(np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5), -1)
        np.testing.assert_allclose(project(camera, position, xmat, points), expected.reshape(-1, 2), atol=1e-9)
        ported = project(camera, jnp.asarray(position, jnp.float32), jnp.asarray(xmat, jnp.float32),
                         jnp.asarray(points, jnp.float32))
        np.testing.assert_allclose(np.asarray(ported), expected.reshape(-1, 2), atol=1e-3)
    overview, wrist = slot_pixels(geometry, np.zeros((2, 3)), pose)
    assert overview.shape == wrist.shape == (2, 2)


def test_the_slot_pixels_are_envs_camera_projections_of_the_scene_cameras():
    """The MuJoCo-free projection of `proposals.vla.geometry` is `envs.camera.project` with the cameras C
    MuJoCo places: the family scene's overview (world) and wrist (on the carrier) cameras, from the mounts
    alone and the tip pose, at random carrier poses, for points around the port layout."""
    from envs.camera import CameraConfig, pixel_rays as camera_pixel_rays, project as camera_project
    from envs.families import FAMILY_SCENE
    from envs.scene import HOME_TIP_HEIGHT_M, camera_mounts
    from proposals.vla.geometry import camera_geometry_from_mounts

    model = mujoco.MjModel.from_xml_string(build_mjcf(FAMILY_SCENE))
    data = mujoco.MjData(model)
    geometry = camera_geometry_from_mounts(*camera_mounts(FAMILY_SCENE), overview_size=(24, 32),
                                           wrist_size=(32, 32))
    rng = np.random.default_rng(5)
    points = FAMILY_SCENE.default_port_positions()[:, None, :] + rng.uniform(-0.01, 0.01, (6, 4, 3))
    points = points.reshape(-1, 3)
    for _ in range(3):
        data.qpos[:6] = np.concatenate([rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.1, 0.1, 3)])
        mujoco.mj_forward(model, data)
        pose = np.concatenate([np.array([0, 0, HOME_TIP_HEIGHT_M]) + data.qpos[:3], data.qpos[3:6]])
        ours = slot_pixels(geometry, points, pose)
        for name, pixels in zip(("overview", "wrist"), ours):
            camera = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            pinhole = getattr(geometry, name)
            config = CameraConfig(width=pinhole.width, height=pinhole.height, fovy_deg=float(model.cam_fovy[camera]))
            position, xmat = data.cam_xpos[camera], data.cam_xmat[camera].reshape(3, 3)
            theirs = np.asarray(camera_project(config, jnp.asarray(position), jnp.asarray(xmat), jnp.asarray(points)))
            np.testing.assert_allclose(pixels, theirs, rtol=1e-5, atol=1e-3, err_msg=name)  # theirs float32
            rays = np.asarray(camera_pixel_rays(config, jnp.asarray(xmat)))
            np.testing.assert_allclose(pixel_rays(pinhole, xmat), rays, atol=1e-6, err_msg=name)


def test_the_carrier_rotation_is_mujocos():
    """The carrier's hinges x, y, z compose as MuJoCo composes them (the wrist camera rides on it)."""
    model = mujoco.MjModel.from_xml_string(build_mjcf(SceneConfig()))
    data = mujoco.MjData(model)
    carrier = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "carrier")
    for angles in ([0.1, -0.2, 0.3], [-0.4, 0.05, -0.6]):
        data.qpos[3:6] = angles
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(data.xmat[carrier].reshape(3, 3), carrier_rotation(np.asarray(angles)), atol=1e-12)
