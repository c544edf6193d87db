"""The proposal model's data: the contract of its shards, their validation, and the batches training reads.

Owns the data contract (`input_spec`, `label_spec`, `INPUT_FIELDS`, `LABEL_FIELDS`, `ROW_FIELDS`,
`SPLITS`), `Resolution`, `validate_arrays` / `validate_shard` (clear errors naming the field, the expected
dtype and shape, and the shard), `write_shard` / `write_manifest` (for generators), `load_dataset` (a folder
of shards and its `manifest.json` -> `ShardDataset`), `data_digest`, and `ShardDataset.batches` (seeded
shuffled minibatches of numpy arrays). Numpy and the standard library only: the simulator's data generator
imports it without torch, the training code converts the batches.

A shard is one `.npz` (`numpy.savez`/`savez_compressed`, no pickled objects) holding exactly these arrays,
N rows each (one row = one observation a proposal is made from, and its labels):

inputs (the model's, `input_spec`; H x W the overview's and h x w the wrist's resolution)
    overview_rgb          uint8   (N, H, W, 3)
    overview_depth        float32 (N, H, W)     m along the optical axis (envs.camera's depth)
    wrist_rgb             uint8   (N, h, w, 3)
    wrist_depth           float32 (N, h, w)
    overview_slot_pixels  float32 (N, 6, 2)     (column, row) of each slot's NOMINAL (believed) mouth, continuous
    wrist_slot_pixels     float32 (N, 6, 2)     pixel coordinates (pixel c spans [c, c + 1)); may lie outside
    port_present          bool    (N, 6)        the nominal layout: which slots hold a port
    believed_ports        float32 (N, 6, 3)     believed mouth positions minus the tool tip's position (m)
    instruction_tokens    int32   (N, 36)       envs.language.tokenize ids, 0 = padding
    instruction_embedding float32 (N, 384)      frozen all-MiniLM-L6-v2 vector of the instruction text
    wrench                float32 (N, 6)        contact wrench at the tip (N, N m)
    pose                  float32 (N, 6)        tip pose: position (m), small-angle rotation (rad)
    stage                 int32   (N,)          committed stage (paco_jax.constants.Stage)
    binding               int32   (N,)          committed binding, -1 none
    goal_reached          bool    (N,)          the task reference is at the committed stage's goal (sensed:
                                                the robot's own reference against its nominal layout)
    frames_age_s          float32 (N,)          observation time minus the frames' capture time (s)
labels (`label_spec`)
    target_slot           int32   (N,)          the instructed slot; -1 where the instruction is not valid
    regime                int32   (N,)          index into paco_jax.constants.REGIMES the part needs
    next_stage            int32   (N,)          the stage to propose
    recovery              bool    (N,)          a recovery cue is due
    valid                 bool    (N,)          the instruction names something present and consistent
    shift                 float32 (N, 3)        the fixture's displacement from its nominal position (m), at
                                                the target port (TaskTruth.fixture_shift)
rows
    split                 (N,)    str (`SPLITS`: "train", "val", "test", "test_paraphrase",
                                  "test_combination") or integer codes 0..4 in that order; "val" and "test"
                                  hold out instance seeds, "test_paraphrase" held-out paraphrases and
                                  templates (envs.language split "test" for the text only),
                                  "test_combination" held-out target colour/shape pairs (both "test")
    instance              int64   (N,)          the task instance a row comes from (rows of one instance
                                                must share a split; validation holds out whole instances)

Value rules checked on load: a valid row's `target_slot` is a present slot, an invalid row's is -1; every row
has at least one present slot; stages and regimes are in range; `binding` is -1 or a slot; floats finite
(depth may be the far plane but not NaN); a slot pixel may be anywhere finite.

`manifest.json` beside the shards: {"format": "paco-vla-shards/1", "resolution": {"overview": [H, W],
"wrist": [h, w]}, "shards": [{"file": name, "rows": N, "sha256": hex}, ...], "counts": {split: rows},
"synthetic": bool, "source": free text, "camera_geometry": the cameras the slot pixels were projected with
(`geometry.geometry_to_dict`; optional, but training copies it into the checkpoint and the source uses it
by default, so a generator should write it)}. The data digest recorded in a checkpoint is the sha256 over the
sorted (file name, file sha256) pairs (`data_digest`).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Iterator, NamedTuple

import numpy as np

from proposals.vla.config import EMBEDDING_DIM, NUM_REGIMES, NUM_SLOTS, NUM_STAGES, TOKEN_LENGTH, VOCABULARY_SIZE

FORMAT = "paco-vla-shards/1"
MANIFEST = "manifest.json"
SPLITS = ("train", "val", "test", "test_paraphrase", "test_combination")


class Resolution(NamedTuple):
    overview: tuple  # (H, W)
    wrist: tuple  # (h, w)


def input_spec(resolution: Resolution) -> dict:
    """name -> (dtype, per-row shape) of every model input."""
    (H, W), (h, w) = resolution
    return {
        "overview_rgb": (np.uint8, (H, W, 3)), "overview_depth": (np.float32, (H, W)),
        "wrist_rgb": (np.uint8, (h, w, 3)), "wrist_depth": (np.float32, (h, w)),
        "overview_slot_pixels": (np.float32, (NUM_SLOTS, 2)), "wrist_slot_pixels": (np.float32, (NUM_SLOTS, 2)),
        "port_present": (np.bool_, (NUM_SLOTS,)), "believed_ports": (np.float32, (NUM_SLOTS, 3)),
        "instruction_tokens": (np.int32, (TOKEN_LENGTH,)), "instruction_embedding": (np.float32, (EMBEDDING_DIM,)),
        "wrench": (np.float32, (6,)), "pose": (np.float32, (6,)), "stage": (np.int32, ()), "binding": (np.int32, ()),
        "goal_reached": (np.bool_, ()), "frames_age_s": (np.float32, ()),
    }


def label_spec() -> dict:
    return {"target_slot": (np.int32, ()), "regime": (np.int32, ()), "next_stage": (np.int32, ()),
            "recovery": (np.bool_, ()), "valid": (np.bool_, ()), "shift": (np.float32, (3,))}


INPUT_FIELDS = tuple(input_spec(Resolution((4, 4), (4, 4))))
LABEL_FIELDS = tuple(label_spec())
ROW_FIELDS = ("split", "instance")


class DataError(ValueError):
    """A shard or manifest that breaks the contract; the message names the file and the field."""


def _describe(dtype, shape) -> str:
    return f"{np.dtype(dtype).name} of shape (N, {', '.join(str(s) for s in shape)})".replace(", )", ")")


def split_codes(split, where: str) -> np.ndarray:
    """(N,) int8 codes (index into SPLITS) of a `split` array of names or integer codes."""
    split = np.asarray(split)
    if split.ndim != 1:
        raise DataError(f"{where}: field 'split' must have shape (N,), got {split.shape}")
    if split.dtype.kind in "US":
        names = split.astype(str)
        unknown = sorted(set(names.tolist()) - set(SPLITS))
        if unknown:
            raise DataError(f"{where}: field 'split' holds unknown names {unknown}; expected {SPLITS}")
        return np.asarray([SPLITS.index(n) for n in names], np.int8)
    if split.dtype.kind in "iu":
        if split.size and (split.min() < 0 or split.max() >= len(SPLITS)):
            raise DataError(f"{where}: field 'split' integer codes must be in [0, {len(SPLITS)}) "
                            f"({', '.join(f'{i}={s}' for i, s in enumerate(SPLITS))}), got {split.min()}..{split.max()}")
        return split.astype(np.int8)
    raise DataError(f"{where}: field 'split' must be str or integer codes, got {split.dtype}")


def validate_arrays(arrays: dict, resolution: Resolution, where: str = "arrays") -> int:
    """Check `arrays` against the contract (exactly the fields, dtypes, shapes and value rules of the module
    docstring); the row count N. Raises `DataError` naming `where`, the field, and what was expected."""
    spec = {**input_spec(resolution), **label_spec()}
    expected = set(spec) | set(ROW_FIELDS)
    missing = [name for name in (*spec, *ROW_FIELDS) if name not in arrays]
    if missing:
        raise DataError(f"{where}: missing field(s) {missing}; a shard holds exactly {sorted(expected)}")
    extra = sorted(set(arrays) - expected)
    if extra:
        raise DataError(f"{where}: unexpected field(s) {extra}; a shard holds exactly {sorted(expected)}")
    rows = None
    for name, (dtype, shape) in spec.items():
        value = np.asarray(arrays[name])
        if value.dtype != np.dtype(dtype) or value.shape[1:] != shape or value.ndim != len(shape) + 1:
            raise DataError(f"{where}: field {name!r} must be {_describe(dtype, shape)}, got "
                            f"{value.dtype.name} of shape {value.shape}")
        if rows is None:
            rows = value.shape[0]
        elif value.shape[0] != rows:
            raise DataError(f"{where}: field {name!r} has {value.shape[0]} rows, the others {rows}")
        if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
            bad = int(np.argmax(~np.isfinite(value).reshape(rows, -1).all(axis=1)))
            raise DataError(f"{where}: field {name!r} must be finite; row {bad} is not")
    codes = split_codes(arrays["split"], where)
    instance = np.asarray(arrays["instance"])
    if instance.dtype != np.int64 or instance.shape != (rows,):
        raise DataError(f"{where}: field 'instance' must be int64 of shape (N,) = ({rows},), got "
                        f"{instance.dtype.name} of shape {instance.shape}")
    if codes.shape != (rows,):
        raise DataError(f"{where}: field 'split' must have shape ({rows},), got {codes.shape}")

    def check(name, ok, rule):
        if not np.all(ok):
            row = int(np.argmax(~np.asarray(ok)))
            raise DataError(f"{where}: field {name!r} {rule}; row {row} has {np.asarray(arrays[name])[row]!r}")

    present = np.asarray(arrays["port_present"])
    target, valid = np.asarray(arrays["target_slot"]), np.asarray(arrays["valid"])
    check("port_present", present.any(axis=1), "must mark at least one present slot per row")
    check("target_slot", np.where(valid, (target >= 0) & (target < NUM_SLOTS), target == -1),
          f"must be a slot in [0, {NUM_SLOTS}) where valid and -1 where not")
    on_present = present[np.arange(rows), np.clip(target, 0, NUM_SLOTS - 1)]
    check("target_slot", ~valid | on_present, "must be a present slot (port_present) where valid")
    for name, count in (("stage", NUM_STAGES), ("next_stage", NUM_STAGES), ("regime", NUM_REGIMES)):
        value = np.asarray(arrays[name])
        check(name, (value >= 0) & (value < count), f"must be in [0, {count})")
    binding = np.asarray(arrays["binding"])
    check("binding", (binding >= -1) & (binding < NUM_SLOTS), f"must be -1 or a slot in [0, {NUM_SLOTS})")
    tokens = np.asarray(arrays["instruction_tokens"])
    check("instruction_tokens", ((tokens >= 0) & (tokens < VOCABULARY_SIZE)).all(axis=1),
          f"must be word ids in [0, {VOCABULARY_SIZE}) (envs.language.VOCABULARY)")
    check("frames_age_s", np.asarray(arrays["frames_age_s"]) >= 0, "must be >= 0")
    return int(rows)


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def data_digest(shards: list) -> str:
    """sha256 over the sorted (file name, file sha256) pairs of a manifest's shard entries."""
    digest = hashlib.sha256()
    for entry in sorted(shards, key=lambda e: e["file"]):
        digest.update(f"{entry['file']}\0{entry['sha256']}\n".encode())
    return digest.hexdigest()


def write_shard(path, arrays: dict, resolution: Resolution, *, compress: bool = True) -> dict:
    """Validate and write one shard; its manifest entry {"file", "rows", "sha256"}."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"write_shard: a shard is an .npz file, got {path.name!r}")
    rows = validate_arrays(arrays, resolution, where=path.name)
    path.parent.mkdir(parents=True, exist_ok=True)
    (np.savez_compressed if compress else np.savez)(path, **{k: np.asarray(v) for k, v in arrays.items()})
    return {"file": path.name, "rows": rows, "sha256": _file_sha256(path)}


def write_manifest(out_dir, entries: list, resolution: Resolution, counts: dict, *, synthetic: bool,
                   source: str, camera_geometry: dict | None = None, extra: dict | None = None) -> Path:
    """The folder's `manifest.json` for shard `entries` (from `write_shard`); `camera_geometry` as
    `geometry.geometry_to_dict` writes it; `extra`: further JSON keys (a generator's plan, its embedding)."""
    manifest = {"format": FORMAT, "resolution": {"overview": list(resolution.overview),
                                                 "wrist": list(resolution.wrist)},
                "shards": list(entries), "counts": {k: int(v) for k, v in counts.items()},
                "synthetic": bool(synthetic), "source": str(source), "digest": data_digest(entries)}
    if camera_geometry is not None:
        manifest["camera_geometry"] = camera_geometry
    for key, value in (extra or {}).items():
        if key in manifest:
            raise ValueError(f"write_manifest: extra key {key!r} is reserved")
        manifest[key] = value
    path = Path(out_dir) / MANIFEST
    path.write_text(json.dumps(manifest, indent=1))
    return path


def read_manifest(data_dir) -> dict:
    data_dir = Path(data_dir)
    path = data_dir / MANIFEST
    if not path.is_file():
        raise DataError(f"{data_dir}: no {MANIFEST} (a data folder holds shards *.npz and their manifest; "
                        "see proposals/vla/data.py)")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise DataError(f"{path}: format must be {FORMAT!r}, got {manifest.get('format')!r}")
    for key in ("resolution", "shards"):
        if key not in manifest:
            raise DataError(f"{path}: missing key {key!r}")
    resolution = manifest["resolution"]
    try:
        manifest["resolution"] = Resolution(tuple(int(v) for v in resolution["overview"]),
                                            tuple(int(v) for v in resolution["wrist"]))
    except (KeyError, TypeError, ValueError) as error:
        raise DataError(f"{path}: resolution must be {{'overview': [H, W], 'wrist': [h, w]}}, got "
                        f"{resolution!r}") from error
    listed = {entry["file"] for entry in manifest["shards"]}
    on_disk = {p.name for p in data_dir.glob("*.npz")}
    if listed != on_disk:
        raise DataError(f"{path}: the manifest lists {sorted(listed - on_disk)} that are not in the folder and the "
                        f"folder has {sorted(on_disk - listed)} that the manifest does not list")
    return manifest


class ShardDataset:
    """Every row of a data folder in memory (numpy), with its split codes and instances."""

    def __init__(self, arrays: dict, split: np.ndarray, instance: np.ndarray, resolution: Resolution,
                 digest: str, manifest: dict):
        self.arrays = arrays
        self.split = split
        self.instance = instance
        self.resolution = resolution
        self.digest = digest
        self.manifest = manifest

    def __len__(self) -> int:
        return len(self.split)

    def indices(self, split: str) -> np.ndarray:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        return np.flatnonzero(self.split == SPLITS.index(split))

    def train_val_indices(self, val_fraction: float, seed: int) -> tuple:
        """(train rows, validation rows): the "val" split where the data has one, else `val_fraction` of the
        train split's instances (whole instances, drawn with `seed`)."""
        train, val = self.indices("train"), self.indices("val")
        if len(train) == 0:
            raise DataError("the data has no 'train' rows")
        if len(val):
            return train, val
        instances = np.unique(self.instance[train])
        if len(instances) < 2:
            raise DataError("no 'val' rows and fewer than 2 train instances to hold one out")
        rng = np.random.default_rng(seed)
        held = rng.choice(instances, max(1, int(round(val_fraction * len(instances)))), replace=False)
        is_held = np.isin(self.instance[train], held)
        return train[~is_held], train[is_held]

    def take(self, rows: np.ndarray, fields=None) -> dict:
        fields = (*INPUT_FIELDS, *LABEL_FIELDS) if fields is None else fields
        return {name: self.arrays[name][rows] for name in fields}

    def batches(self, rows: np.ndarray, batch_size: int, rng: np.random.Generator, *,
                shuffle: bool = True, drop_last: bool = True) -> Iterator[dict]:
        """One pass over `rows` in minibatches (shuffled with `rng`)."""
        order = rng.permutation(rows) if shuffle else np.asarray(rows)
        stop = len(order) - (len(order) % batch_size if drop_last else 0)
        for start in range(0, stop, batch_size):
            yield self.take(order[start:start + batch_size])


def load_dataset(data_dir) -> ShardDataset:
    """Every shard of `data_dir` (its manifest's list), validated and checked against the manifest."""
    data_dir = Path(data_dir)
    manifest = read_manifest(data_dir)
    resolution = manifest["resolution"]
    parts = []
    for entry in manifest["shards"]:
        path = data_dir / entry["file"]
        actual = _file_sha256(path)
        if actual != entry["sha256"]:
            raise DataError(f"{path}: sha256 {actual} differs from the manifest's {entry['sha256']}")
        with np.load(path, allow_pickle=False) as handle:
            arrays = {name: handle[name] for name in handle.files}
        rows = validate_arrays(arrays, resolution, where=str(path))
        if rows != entry["rows"]:
            raise DataError(f"{path}: {rows} rows, the manifest says {entry['rows']}")
        parts.append(arrays)
    if not parts:
        raise DataError(f"{data_dir}: the manifest lists no shards")
    fields = (*INPUT_FIELDS, *LABEL_FIELDS)
    arrays = {name: np.concatenate([p[name] for p in parts]) for name in fields}
    split = np.concatenate([split_codes(p["split"], "split") for p in parts])
    instance = np.concatenate([p["instance"] for p in parts])
    pairs = np.unique(np.stack([instance, split.astype(np.int64)], axis=1), axis=0)
    shared = pairs[:-1, 0][pairs[1:, 0] == pairs[:-1, 0]]
    if len(shared):
        raise DataError(f"{data_dir}: instance {int(shared[0])} has rows in more than one split (hold out whole "
                        "instances)")
    return ShardDataset(arrays, split, instance, resolution, data_digest(manifest["shards"]), manifest)
