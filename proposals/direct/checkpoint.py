"""Checkpoints of the direct policies: one safetensors file with the weights, the normalisation statistics and,
in its header, everything needed to rebuild the policy.

Owns `save_checkpoint`, `load_checkpoint` and `read_checkpoint_metadata`. The state dict holds the network
weights and both `FeatureNormaliser`s' buffers (training-set statistics), so a loaded policy normalises and
denormalises exactly as the trained one did. The header (string metadata) holds the policy name, its
config and `DataShape` as JSON, and whatever the caller adds (the training data's digest, the preset, the
seed). Non-persistent buffers (noise schedules, attention masks) are rebuilt from the config.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from proposals.direct.base import DirectPolicy, policy_class
from proposals.direct.data import DataShape

CHECKPOINT_FORMAT = "paco-direct-policy/1"


def save_checkpoint(policy: DirectPolicy, path, extra_metadata: dict | None = None) -> Path:
    from safetensors.torch import save_file
    path = Path(path)
    if path.suffix != ".safetensors":
        raise ValueError(f"save_checkpoint: the path must end in .safetensors, got {path.name!r}")
    tensors = {name: value.detach().to("cpu").contiguous() for name, value in policy.state_dict().items()}
    metadata = {"format": CHECKPOINT_FORMAT, "policy": policy.name, "config": json.dumps(policy.config_dict()),
                "data_shape": json.dumps(dataclasses.asdict(policy.data_shape))}
    for key, value in (extra_metadata or {}).items():
        if key in metadata:
            raise ValueError(f"save_checkpoint: metadata key {key!r} is reserved")
        metadata[key] = value if isinstance(value, str) else json.dumps(value)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path), metadata=metadata)
    return path


def read_checkpoint_metadata(path) -> dict:
    from safetensors import safe_open
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist")
    with safe_open(str(path), framework="pt") as handle:
        metadata = handle.metadata() or {}
    if metadata.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"checkpoint {path.name}: not a {CHECKPOINT_FORMAT} file (format {metadata.get('format')!r})")
    return metadata


def load_checkpoint(path, device="cpu") -> DirectPolicy:
    """The policy of a checkpoint, in eval mode on `device`."""
    from safetensors.torch import load_file
    metadata = read_checkpoint_metadata(path)
    cls = policy_class(metadata["policy"])
    policy = cls(cls.config_class(**json.loads(metadata["config"])), DataShape(**json.loads(metadata["data_shape"])))
    policy.load_state_dict(load_file(str(path), device="cpu"), strict=True)
    return policy.to(device).eval()
