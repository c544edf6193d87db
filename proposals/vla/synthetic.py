"""SYNTHETIC training data for tests only: a learnable stand-in for the simulator's shards, same contract.

Owns `synthetic_shards(out_dir, n, seed, resolution)` (writes shards + manifest marked `"synthetic": true`),
`synthetic_arrays` (the rows as a dict, in memory), `synthetic_camera_geometry` and
`synthetic_sentence_embedding`. Nothing here runs the simulator and nothing here may be used to train the
committed checkpoint: the real data come from the MJX generator (the lead's), to the contract of `data.py`.

What it renders (numpy ray casting of planes and one box, in the pinhole conventions of `geometry.py`):
six slots on a line along x, 40 mm apart, in shuffled order; 2 to 6 of them hold a port, a flat block on
the plane z = 0 in its colour (`envs.scene.PORT_COLOURS`) with a dark hole, whose outline depends on its
shape (square, wide, slot, small: exaggerated so the shape shows at 32 x 32 in the overview); a grey table
20 mm below; the connector, an 8 mm box above the tip, coloured and shaded by material (rubber dark and
matte, plastic light, metal grey with a highlight, after `envs.scene.MATERIALS`). Both views come from
`synthetic_camera_geometry`: the overview framed on the six slots from the front at 60 degrees elevation, the
wrist camera on the carrier as `envs.scene.camera_mounts` places it on branch camera (25 mm behind and beside
the tip, 40 mm up, 22 degrees). Images get a random gain and pixel noise, depth a 0.3 mm noise.

The task (per row, one row per instance):

* layout and instruction from `envs.language` (`sample_layout`, `generate_instruction`): the family drawn
  uniformly, the part's material uniformly; 20% counterfactual (wrong object or contradictory: `valid`
  False, `target_slot` -1); `modes` restricts the reference modes (colour, shape, relations);
  `language_split` "train" for the train and val rows, "test" (held-out templates and targets) for test rows;
* the fixture is shifted by up to 3 mm in x and y (half of the recovery family's rows, 15% of the others),
  drawn at the shifted place while the slot pixels stay nominal: `shift` is the displacement;
* the stage: APPROACH (tip at the layout's middle, 30 mm up, or at the hover point 4 mm above the target:
  then `next_stage` is ALIGN), ALIGN (above the target at 1.5-4 mm, or at the 0.5 mm mouth gap: then
  INSERT), INSERT (at or below the mouth; stays INSERT); the committed binding is the target once aligned;
* the wrench: in INSERT a lateral contact force up to twice the part's admissible force
  (`envs.scene.MATERIALS`), `recovery` where it passes `RECOVERY_CUE_FRACTION` of it (the oracle's rule);
* `regime` is the material's (`MATERIAL_REGIME`).

The sentence embedding is a SYNTHETIC stand-in for MiniLM (`synthetic_sentence_embedding`): a fixed random
384-d vector per word, summed over the words and normalised, so it carries the words but not their order
(as mean pooling hardly does).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from envs import language
from envs.scene import CONNECTOR_MATERIALS as MATERIALS, PORT_COLOURS  # the connector's parts (not the EV inlet)
from paco_jax.constants import MATERIAL_REGIME, RECOVERY_CUE_FRACTION, Stage
from proposals.vla.config import EMBEDDING_DIM, NUM_SLOTS, TOKEN_LENGTH
from proposals.vla.data import Resolution, SPLITS, write_manifest, write_shard
from proposals.vla.geometry import (CameraGeometry, PinholeCamera, geometry_to_dict, pixel_rays, slot_pixels,
                                    wrist_camera_pose, xmat_from_xyaxes)

SLOT_SPACING_M = 0.040
TABLE_Z_M = -0.020
HOLE_Z_M = -0.008
FAR_M = 2.0
HOME_HEIGHT_M = 0.030
HOVER_M, MOUTH_GAP_M = 0.004, 0.0005
# (block half x, block half y, hole half x, hole half y) per shape of envs.language.SHAPES, m
SHAPE_HALVES_M = {0: (0.012, 0.012, 0.0045, 0.0045), 1: (0.017, 0.009, 0.0065, 0.0045),
                  2: (0.007, 0.015, 0.0025, 0.0070), 3: (0.008, 0.008, 0.0028, 0.0028)}
CONNECTOR_HALF_M, CONNECTOR_LENGTH_M = 0.004, 0.020
TABLE_RGB = np.array([0.42, 0.42, 0.40])
HOLE_RGB = np.array([0.06, 0.06, 0.07])
LIGHT = np.array([0.3, 0.5, -1.0]) / np.linalg.norm([0.3, 0.5, -1.0])


def _look_at(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    return xmat_from_xyaxes(np.concatenate([right, np.cross(right, forward)]))


def synthetic_camera_geometry(resolution: Resolution) -> CameraGeometry:
    """The synthetic scene's cameras (see the module docstring) at `resolution`."""
    elevation = math.radians(60.0)
    back = np.array([0.0, -math.cos(elevation), math.sin(elevation)])
    reach = (NUM_SLOTS - 1) / 2 * SLOT_SPACING_M + 0.022
    distance = reach / math.tan(math.radians(40.0) / 2) + 0.05
    overview_position = distance * back
    wrist_position = np.array([-0.025, -0.025, 0.040])
    (H, W), (h, w) = resolution
    return CameraGeometry(
        PinholeCamera(overview_position, _look_at(overview_position, np.zeros(3)), 40.0, int(H), int(W)),
        PinholeCamera(wrist_position, _look_at(wrist_position, (-0.002, -0.002, -0.002)), 22.0, int(h), int(w)))


_WORD_VECTORS = np.random.default_rng(20260).standard_normal((len(language.VOCABULARY), EMBEDDING_DIM))


def synthetic_sentence_embedding(tokens: np.ndarray) -> np.ndarray:
    """(..., 384) float32: the SYNTHETIC stand-in for the MiniLM vector (a bag of fixed random word vectors)."""
    tokens = np.asarray(tokens)
    counts = (tokens[..., None] == np.arange(len(language.VOCABULARY))).sum(axis=-2).astype(np.float64)
    counts[..., language.PAD_ID] = 0
    vectors = counts @ _WORD_VECTORS
    return (vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-9)).astype(np.float32)


def _render(camera: PinholeCamera, position, xmat, ports, tip, material, rng):
    """(rgb uint8 (H, W, 3), depth float32 (H, W)) of one view: `ports` a list of (x, y, colour, shape)."""
    rays = pixel_rays(camera, xmat)  # (H, W, 3)
    depth = np.full(rays.shape[:2], FAR_M)
    rgb = np.zeros(rays.shape[:2] + (3,))
    dz = rays[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_top = np.where(dz < 0, (0.0 - position[2]) / dz, np.inf)
        t_table = np.where(dz < 0, (TABLE_Z_M - position[2]) / dz, np.inf)
        t_hole = np.where(dz < 0, (HOLE_Z_M - position[2]) / dz, np.inf)
    table = np.isfinite(t_table) & (t_table < FAR_M)
    depth[table] = t_table[table]
    rgb[table] = TABLE_RGB * (0.9 + 0.1 * np.cos(40 * (position[0] + t_table[table, None] * rays[table][:, :1])))
    top = position[:2] + t_top[..., None] * rays[..., :2]
    hole_floor = position[:2] + t_hole[..., None] * rays[..., :2]
    for x, y, colour, shape in ports:
        bx, by, hx, hy = SHAPE_HALVES_M[int(shape)]
        on_block = (np.abs(top[..., 0] - x) < bx) & (np.abs(top[..., 1] - y) < by) & np.isfinite(t_top)
        in_hole = on_block & (np.abs(top[..., 0] - x) < hx) & (np.abs(top[..., 1] - y) < hy)
        block = on_block & ~in_hole
        shade = 0.35 + 0.65 * max(0.0, float(-LIGHT[2]))
        depth[block] = t_top[block]
        rgb[block] = np.asarray(PORT_COLOURS[int(colour)][:3]) * shade
        floor = in_hole & (np.abs(hole_floor[..., 0] - x) < hx) & (np.abs(hole_floor[..., 1] - y) < hy)
        depth[in_hole] = np.where(floor[in_hole], t_hole[in_hole], t_top[in_hole])
        rgb[in_hole] = HOLE_RGB
    # the connector: a box from the tip up, slab test
    low = np.array([tip[0] - CONNECTOR_HALF_M, tip[1] - CONNECTOR_HALF_M, tip[2]])
    high = np.array([tip[0] + CONNECTOR_HALF_M, tip[1] + CONNECTOR_HALF_M, tip[2] + CONNECTOR_LENGTH_M])
    with np.errstate(divide="ignore", invalid="ignore"):
        safe = np.where(np.abs(rays) < 1e-12, 1e-12, rays)
        t1, t2 = (low - position) / safe, (high - position) / safe
    t_enter = np.minimum(t1, t2)
    t_near, t_far = t_enter.max(axis=-1), np.maximum(t1, t2).min(axis=-1)
    hit = (t_near <= t_far) & (t_near > 0) & (t_near < depth)
    axis = np.argmax(t_enter, axis=-1)
    normal = np.zeros(rays.shape)
    np.put_along_axis(normal, axis[..., None], -np.sign(np.take_along_axis(rays, axis[..., None], -1)), -1)
    spec = MATERIALS[int(material)]
    lambert = np.clip(normal @ -LIGHT, 0, 1)
    half = -LIGHT - rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    half /= np.linalg.norm(half, axis=-1, keepdims=True)
    highlight = spec.specular * np.clip((normal * half).sum(-1), 0, 1) ** (128 * max(spec.specular, 0.05))
    connector = np.asarray(spec.rgba[:3]) * (0.35 + 0.65 * lambert)[..., None] + highlight[..., None]
    depth[hit] = t_near[hit]
    rgb[hit] = connector[hit]
    rgb = rgb * rng.uniform(0.85, 1.15) + rng.normal(0, 0.02, rgb.shape)
    depth = np.where(depth < FAR_M, depth + rng.normal(0, 3e-4, depth.shape), depth)
    return (np.clip(rgb, 0, 1) * 255).round().astype(np.uint8), depth.astype(np.float32)


def _row(rng: np.random.Generator, geometry: CameraGeometry, *, language_split: str, modes, counterfactual_p):
    slot_x = (np.arange(NUM_SLOTS) - (NUM_SLOTS - 1) / 2) * SLOT_SPACING_M
    count = int(rng.integers(2, NUM_SLOTS + 1))
    slots = np.sort(rng.choice(NUM_SLOTS, count, replace=False))
    drawn, target_port = language.sample_layout(rng, count, split=language_split)
    # port p of the layout sits in slot slots[order[p]]: a shuffled assignment, so slot index says nothing
    assignment = rng.permutation(slots)
    layout = language.make_layout(drawn.colours, drawn.shapes, slot_x[assignment])
    family = language.FAMILIES[int(rng.integers(len(language.FAMILIES)))]
    material = int(rng.integers(len(MATERIALS)))
    counterfactual = "none"
    if rng.random() < counterfactual_p:
        counterfactual = ("wrong_object", "contradictory")[int(rng.integers(2))]
    family_modes = None if modes is None else [m for m in language.DEFAULT_MODES[family] if m in modes] or modes
    instruction = language.generate_instruction(layout, target_port, family=family, material=material, rng=rng,
                                                split=language_split, counterfactual=counterfactual,
                                                modes=family_modes)
    valid = language.instruction_valid(instruction.reference, layout, material)
    target_slot = int(assignment[target_port])
    present = np.zeros(NUM_SLOTS, bool)
    present[slots] = True

    shift = np.zeros(3)
    if rng.random() < (0.5 if family == "recovery" else 0.15):
        shift[:2] = rng.uniform(-0.003, 0.003, 2)
    belief_error = np.concatenate([rng.uniform(-2e-4, 2e-4, (NUM_SLOTS, 2)), np.zeros((NUM_SLOTS, 1))], axis=1)
    nominal = np.stack([slot_x, np.zeros(NUM_SLOTS), np.zeros(NUM_SLOTS)], axis=1)
    believed = nominal + belief_error
    goal = believed[target_slot]

    stage = int(rng.choice([Stage.APPROACH, Stage.ALIGN, Stage.INSERT], p=[0.4, 0.3, 0.3])) if valid else 0
    at_goal = valid and rng.random() < 0.5
    lateral_error = np.concatenate([rng.uniform(-5e-4, 5e-4, 2), [0.0]])
    if stage == Stage.APPROACH:
        tip = goal + [0, 0, HOVER_M] + lateral_error * 0.2 if at_goal else \
            np.array([rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), HOME_HEIGHT_M])
        next_stage = Stage.ALIGN if at_goal else Stage.APPROACH
    elif stage == Stage.ALIGN:
        tip = goal + lateral_error + [0, 0, MOUTH_GAP_M if at_goal else rng.uniform(0.0015, HOVER_M)]
        next_stage = Stage.INSERT if at_goal else Stage.ALIGN
    else:
        tip = goal + shift + lateral_error + [0, 0, rng.uniform(-0.004, MOUTH_GAP_M)]
        next_stage = Stage.INSERT
    pose = np.concatenate([tip, rng.uniform(-0.01, 0.01, 3)])
    binding = target_slot if (valid and (stage > Stage.APPROACH or (at_goal and rng.random() < 0.5))) else -1

    limit = MATERIALS[material].force_limit_n
    wrench = np.concatenate([rng.normal(0, 0.1, 3), rng.normal(0, 0.002, 3)])
    if stage == Stage.INSERT:
        angle, magnitude = rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * limit)
        wrench[:3] += [magnitude * np.cos(angle), magnitude * np.sin(angle), rng.uniform(0, limit)]
        wrench[3:] += rng.normal(0, 0.02 * limit, 3) * 0.01
    recovery = bool(np.hypot(wrench[0], wrench[1]) > RECOVERY_CUE_FRACTION * limit)

    tokens = language.tokenize(instruction.text, TOKEN_LENGTH)
    ports = [(layout.x_m[p] + shift[0], shift[1], layout.colours[p], layout.shapes[p]) for p in range(count)]
    overview_px, wrist_px = slot_pixels(geometry, believed, pose)
    overview_rgb, overview_depth = _render(geometry.overview, geometry.overview.position, geometry.overview.xmat,
                                           ports, tip, material, rng)
    wrist_position, wrist_xmat = wrist_camera_pose(geometry.wrist, pose)
    wrist_rgb, wrist_depth = _render(geometry.wrist, wrist_position, wrist_xmat, ports, tip, material, rng)
    return {
        "overview_rgb": overview_rgb, "overview_depth": overview_depth, "wrist_rgb": wrist_rgb,
        "wrist_depth": wrist_depth, "overview_slot_pixels": overview_px.astype(np.float32),
        "wrist_slot_pixels": wrist_px.astype(np.float32), "port_present": present,
        "believed_ports": (believed - tip).astype(np.float32), "instruction_tokens": tokens,
        "wrench": wrench.astype(np.float32), "pose": pose.astype(np.float32), "stage": np.int32(stage),
        "binding": np.int32(binding), "goal_reached": np.bool_(next_stage != stage),
        "frames_age_s": np.float32(rng.uniform(0, 0.1)),
        "target_slot": np.int32(target_slot if valid else -1), "regime": np.int32(MATERIAL_REGIME[material]),
        "next_stage": np.int32(next_stage), "recovery": np.bool_(recovery), "valid": np.bool_(valid),
        "shift": shift.astype(np.float32),
    }


def synthetic_arrays(n: int, seed: int, resolution: Resolution, *, split: str = "train", modes=None,
                     counterfactual_p: float = 0.2, first_instance: int = 0) -> dict:
    """`n` SYNTHETIC rows of one split as contract arrays (`data.py`), drawn from `seed`."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if modes is not None and (not modes or any(m not in language.MODES for m in modes)):
        raise ValueError(f"modes must be a non-empty subset of {language.MODES}, got {modes!r}")
    rng = np.random.default_rng(seed)
    geometry = synthetic_camera_geometry(resolution)
    language_split = "test" if split.startswith("test") else "train"
    rows = [_row(rng, geometry, language_split=language_split, modes=modes, counterfactual_p=counterfactual_p)
            for _ in range(n)]
    arrays = {name: np.stack([row[name] for row in rows]) for name in rows[0]}
    arrays["instruction_embedding"] = synthetic_sentence_embedding(arrays["instruction_tokens"])
    arrays["split"] = np.full(n, split)
    arrays["instance"] = np.arange(first_instance, first_instance + n, dtype=np.int64)
    return arrays


def synthetic_shards(out_dir, n: int, seed: int, resolution=((32, 32), (32, 32)), *, val_fraction: float = 0.2,
                     test_fraction: float = 0.0, rows_per_shard: int = 1024, modes=None,
                     counterfactual_p: float = 0.2) -> Path:
    """Write `n` SYNTHETIC rows (train / val / test by the fractions) as shards and a manifest marked
    synthetic into `out_dir`; the folder. `resolution`: ((H, W), (h, w)) of the overview and wrist views."""
    resolution = Resolution(*(tuple(int(v) for v in size) for size in resolution))
    if not (isinstance(n, int) and n >= 1):
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    if not (0 <= val_fraction and 0 <= test_fraction and val_fraction + test_fraction < 1):
        raise ValueError(f"val_fraction and test_fraction must be >= 0 with a sum < 1, got {val_fraction}, "
                         f"{test_fraction}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    counts = {"val": int(round(n * val_fraction)), "test": int(round(n * test_fraction))}
    counts["train"] = n - counts["val"] - counts["test"]
    entries, first = [], 0
    written = ("train", "val", "test")
    seeds = np.random.SeedSequence(seed).spawn(len(written))
    for split, split_seed in zip(written, seeds):
        total = counts[split]
        shard_seeds = split_seed.spawn(max(1, math.ceil(total / rows_per_shard)))
        for index, start in enumerate(range(0, total, rows_per_shard)):
            size = min(rows_per_shard, total - start)
            arrays = synthetic_arrays(size, int(shard_seeds[index].generate_state(1)[0]), resolution, split=split,
                                      modes=modes, counterfactual_p=counterfactual_p, first_instance=first)
            first += size
            entries.append(write_shard(out_dir / f"synthetic-{split}-{index:04d}.npz", arrays, resolution))
    write_manifest(out_dir, entries, resolution, counts, synthetic=True,
                   source=f"proposals.vla.synthetic.synthetic_shards(n={n}, seed={seed}, modes={modes})",
                   camera_geometry=geometry_to_dict(synthetic_camera_geometry(resolution)))
    return out_dir
