"""Checkpoints of the proposal model: one safetensors file, the weights and, in its header, how to rebuild it.

Owns `save_checkpoint`, `read_metadata`, `load_weights` (name -> float32 numpy array; needs the
`safetensors` package and numpy only, no torch: the source loads a checkpoint on the accelerator this way);
`model.load_model` builds the torch model from it. `DEFAULT_CHECKPOINT`
is where the committed checkpoint lives, `MAX_CHECKPOINT_BYTES` its size limit (10 MB).

Header metadata (strings): `format`, `config` (VLAConfig JSON), `data_digest` (`data.data_digest`),
`git_revision`, `training_seconds`, `machine`, and what the trainer adds (settings, seed, steps, metrics).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from proposals.vla.config import VLAConfig

FORMAT = "paco-vla-model/1"
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "paco_vla.safetensors"
MAX_CHECKPOINT_BYTES = 10 * 1024 * 1024
REQUIRED_METADATA = ("config", "data_digest", "git_revision", "training_seconds", "machine")
TRAIN_COMMAND = "paco train proposal --data DIR --out DIR (python -m proposals.vla.train)"


def missing_checkpoint_error(path) -> FileNotFoundError:
    return FileNotFoundError(
        f"no proposal-model checkpoint at {str(path)!r}. Train one on simulator shards with `{TRAIN_COMMAND}` "
        f"and copy DIR/model.safetensors to {DEFAULT_CHECKPOINT} (or pass checkpoint_path=...)")


def save_checkpoint(state_dict: dict, config: VLAConfig, path, metadata: dict) -> Path:
    """Write `state_dict` (name -> torch tensor or numpy array) as float32 with the header metadata."""
    from safetensors.numpy import save_file
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(f"save_checkpoint: the path must end in .safetensors, got {path.name!r}")
    missing = [key for key in REQUIRED_METADATA if key != "config" and key not in metadata]
    if missing:
        raise ValueError(f"save_checkpoint: metadata needs {missing}")
    header = {"format": FORMAT, "config": config.to_json()}
    for key, value in metadata.items():
        if key in header:
            raise ValueError(f"save_checkpoint: metadata key {key!r} is reserved")
        header[key] = value if isinstance(value, str) else json.dumps(value)
    arrays = {}
    for name, value in state_dict.items():
        array = value.detach().cpu().numpy() if hasattr(value, "detach") else np.asarray(value)
        arrays[name] = np.ascontiguousarray(array, np.float32)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(arrays, str(path), metadata=header)
    return path


def read_metadata(path) -> dict:
    """The header of a checkpoint (a FileNotFoundError saying how to train one where there is none)."""
    from safetensors import safe_open
    path = Path(path)
    if not path.is_file():
        raise missing_checkpoint_error(path)
    with safe_open(str(path), framework="numpy") as handle:
        metadata = dict(handle.metadata() or {})
    if metadata.get("format") != FORMAT:
        raise ValueError(f"{path}: not a {FORMAT} checkpoint (format {metadata.get('format')!r})")
    return metadata


def load_weights(path) -> tuple:
    """(VLAConfig, {name: float32 numpy array}, metadata) of a checkpoint, without torch."""
    from safetensors.numpy import load_file
    metadata = read_metadata(path)
    return VLAConfig.from_json(metadata["config"]), load_file(str(path)), metadata
