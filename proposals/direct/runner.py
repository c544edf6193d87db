"""Closed-loop execution of a trained direct policy for a batch of environments at once.

Owns `ObservationBatch` (what the environment passes once per policy period), `PolicyRunner` and
`make_runner(checkpoint_or_policy, batch_size, device)`. The runner keeps, per environment instance,

* the observation history the policy needs (Diffusion Policy and Octo: the last 2; after a reset the
  first observation fills the history, marked as padding where the policy masks padding, exactly as the
  training windows are edge-padded at an episode's start);
* the policy's own execution state:
  - "receding" (Diffusion Policy: predict 16, execute the 8 from index 1, re-plan; Octo: execute its chunk
    of 4; OpenVLA: one action per query; ACT without ensembling): a queue of planned actions and its read
    position; only instances whose queue is empty (or that were just reset) are re-planned, in one batched
    call, so instances desynchronised by resets cost no extra queries;
  - "ensemble" (ACT): the last k chunks with the period each was predicted in; the action for the current
    period averages every chunk that covers it, weights exp(-m i) with i = 0 for the oldest prediction.

`reset(mask)` clears the state of the instances where `mask` is True (all when None); the others carry on.
`act(observation) -> (B, 6)` float32 actions in action units on the runner's device. Inputs are torch
tensors (or anything with `__dlpack__`, e.g. a JAX array, taken zero-copy with `torch.from_dlpack`, or
numpy arrays); a wrong shape or dtype is a ValueError naming the field. Instances never mix: a non-finite
input gives non-finite actions for that instance only (the direct route's gate handles them).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from proposals.direct.base import DirectPolicy
from proposals.direct.checkpoint import load_checkpoint
from proposals.direct.common import resolve_device
from proposals.direct.data import ObservationWindow


class ObservationBatch(NamedTuple):
    images: torch.Tensor  # uint8 (B, V, H, W, 4)
    instruction_embedding: torch.Tensor  # float32 (B, 384)
    instruction_tokens: torch.Tensor  # int32 or int64 (B, L)
    proprio: torch.Tensor  # float32 (B, P), raw units


def as_torch(value, device: torch.device) -> torch.Tensor:
    """A torch tensor on `device` from a tensor, a DLPack-capable array (JAX, CuPy) or a numpy array."""
    if isinstance(value, torch.Tensor):
        tensor = value
    elif isinstance(value, np.ndarray):
        tensor = torch.from_numpy(value)
    elif hasattr(value, "__dlpack__"):
        tensor = torch.from_dlpack(value)
    else:
        raise TypeError(f"expected a torch tensor, a DLPack-capable array or a numpy array, got {type(value).__name__}")
    return tensor.to(device, non_blocking=True)


class PolicyRunner:
    def __init__(self, policy: DirectPolicy, batch_size: int, device, seed: int = 0,
                 inference_batch_size: int | None = None):
        if not (isinstance(batch_size, int) and batch_size >= 1):
            raise ValueError(f"batch_size must be an integer >= 1, got {batch_size!r}")
        if inference_batch_size is not None and inference_batch_size < 1:
            raise ValueError(f"inference_batch_size must be None or >= 1, got {inference_batch_size!r}")
        self.device = resolve_device(device)
        self.policy = policy.to(self.device).eval()
        self.batch_size = batch_size
        self.inference_batch_size = inference_batch_size or batch_size
        self.execution = policy.execution
        self.horizon = policy.window_spec.observation_horizon
        self.generator = torch.Generator(device=self.device).manual_seed(seed)
        shape = policy.data_shape
        B, T = batch_size, self.horizon
        self.images = torch.zeros((B, T, shape.views, shape.image_height, shape.image_width, shape.image_channels),
                                  dtype=torch.uint8, device=self.device)
        self.proprio = torch.zeros((B, T, shape.proprio_dim), device=self.device)
        self.observation_valid = torch.zeros((B, T), dtype=torch.bool, device=self.device)
        self.instruction_embedding = torch.zeros((B, shape.embedding_dim), device=self.device)
        self.instruction_tokens = torch.zeros((B, shape.instruction_length), dtype=torch.int64, device=self.device)
        self.steps_since_reset = torch.zeros(B, dtype=torch.int64, device=self.device)
        self.replanned = torch.zeros(B, dtype=torch.bool, device=self.device)  # which instances queried last act
        if self.execution.mode == "receding":
            self.plan = torch.zeros((B, self.execution.executed_steps, shape.action_dim), device=self.device)
            self.plan_index = torch.full((B,), self.execution.executed_steps, dtype=torch.int64, device=self.device)
        else:
            chunk = policy.window_spec.action_count
            self.chunks = torch.zeros((B, chunk, chunk, shape.action_dim), device=self.device)
            self.chunk_made_at = torch.full((B, chunk), -1, dtype=torch.int64, device=self.device)

    # ---------------------------------------------------------------- state
    def reset(self, mask=None) -> None:
        """Forget history and plans of the instances where `mask` (bool (B,)) is True; all when None."""
        if mask is None:
            mask = torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
        mask = as_torch(mask, self.device)
        if mask.dtype != torch.bool or tuple(mask.shape) != (self.batch_size,):
            raise ValueError(f"reset mask must be bool of shape ({self.batch_size},), got {mask.dtype} "
                             f"of shape {tuple(mask.shape)}")
        self.steps_since_reset[mask] = 0
        self.observation_valid[mask] = False
        if self.execution.mode == "receding":
            self.plan_index[mask] = self.execution.executed_steps
        else:
            self.chunk_made_at[mask] = -1

    def _checked(self, observation) -> ObservationBatch:
        if not isinstance(observation, ObservationBatch):
            raise TypeError(f"act() takes an ObservationBatch, got {type(observation).__name__}")
        shape = self.policy.data_shape
        B = self.batch_size
        expected = {
            "images": ((torch.uint8,), (B, shape.views, shape.image_height, shape.image_width, shape.image_channels)),
            "instruction_embedding": ((torch.float32,), (B, shape.embedding_dim)),
            "instruction_tokens": ((torch.int32, torch.int64), (B, shape.instruction_length)),
            "proprio": ((torch.float32,), (B, shape.proprio_dim)),
        }
        fields = {}
        for field, (dtypes, dims) in expected.items():
            value = as_torch(getattr(observation, field), self.device)
            if value.dtype not in dtypes or tuple(value.shape) != dims:
                raise ValueError(f"observation.{field} must be {' or '.join(map(str, dtypes))} of shape {dims}, "
                                 f"got {value.dtype} of shape {tuple(value.shape)}")
            fields[field] = value
        fields["instruction_tokens"] = fields["instruction_tokens"].to(torch.int64)
        return ObservationBatch(**fields)

    def _push(self, observation: ObservationBatch) -> None:
        fresh = self.steps_since_reset == 0
        self.images = torch.cat([self.images[:, 1:], observation.images[:, None]], dim=1)
        self.proprio = torch.cat([self.proprio[:, 1:], observation.proprio[:, None]], dim=1)
        self.observation_valid = torch.cat([self.observation_valid[:, 1:],
                                            torch.ones_like(self.observation_valid[:, :1])], dim=1)
        if fresh.any():  # a fresh instance's history is its first observation repeated, earlier steps padding
            self.images[fresh] = observation.images[fresh, None]
            self.proprio[fresh] = observation.proprio[fresh, None]
            self.observation_valid[fresh] = False
            self.observation_valid[fresh, -1] = True
        self.instruction_embedding = observation.instruction_embedding
        self.instruction_tokens = observation.instruction_tokens

    def _predict(self, rows: torch.Tensor) -> torch.Tensor:
        """Chunks (len(rows), n, 6) for the instances `rows`, in sub-batches of `inference_batch_size`."""
        chunks = []
        for start in range(0, rows.numel(), self.inference_batch_size):
            index = rows[start:start + self.inference_batch_size]
            window = ObservationWindow(self.images[index], self.proprio[index], self.observation_valid[index],
                                       self.instruction_embedding[index], self.instruction_tokens[index])
            chunks.append(self.policy.predict_chunk(window, self.generator))
        return torch.cat(chunks)

    # ---------------------------------------------------------------- acting
    @torch.no_grad()  # not inference_mode: the state tensors are updated in place by reset() outside it
    def act(self, observation: ObservationBatch) -> torch.Tensor:
        self._push(self._checked(observation))
        batch = torch.arange(self.batch_size, device=self.device)
        if self.execution.mode == "receding":
            steps, offset = self.execution.executed_steps, self.execution.chunk_offset
            self.replanned = self.plan_index >= steps
            rows = self.replanned.nonzero().squeeze(1)
            if rows.numel():
                self.plan[rows] = self._predict(rows)[:, offset:offset + steps]
                self.plan_index[rows] = 0
            action = self.plan[batch, self.plan_index]
            self.plan_index += 1
        else:
            action = self._ensemble_step(batch)
        self.steps_since_reset += 1
        return action

    def _ensemble_step(self, batch: torch.Tensor) -> torch.Tensor:
        chunk_length = self.chunks.shape[1]
        now = self.steps_since_reset
        slot = now % chunk_length
        self.replanned = torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
        self.chunks[batch, slot] = self._predict(batch)
        self.chunk_made_at[batch, slot] = now
        age = now[:, None] - self.chunk_made_at  # periods since each stored chunk was predicted
        covers = (self.chunk_made_at >= 0) & (age < chunk_length)
        candidates = self.chunks[batch[:, None], torch.arange(chunk_length, device=self.device)[None],
                                 age.clamp(0, chunk_length - 1)]  # (B, k, 6): each chunk's action for now
        # i = 0 for the oldest covering prediction (ACT's w_i = exp(-m i), w_0 the oldest).
        order = covers.sum(1, keepdim=True) - 1 - age
        weights = torch.exp(-self.execution.ensemble_decay * order.to(torch.float32)) * covers
        return (weights[..., None] * candidates).sum(1) / weights.sum(1, keepdim=True)


def make_runner(checkpoint_or_policy, batch_size: int, device="auto", seed: int = 0,
                inference_batch_size: int | None = None) -> PolicyRunner:
    """A runner for a checkpoint path (loaded onto `device`) or a policy object (moved to `device`)."""
    if isinstance(checkpoint_or_policy, (str, Path)):
        policy = load_checkpoint(checkpoint_or_policy, resolve_device(device))
    elif isinstance(checkpoint_or_policy, DirectPolicy):
        policy = checkpoint_or_policy
    else:
        raise TypeError(f"make_runner takes a checkpoint path or a DirectPolicy, got {type(checkpoint_or_policy).__name__}")
    return PolicyRunner(policy, batch_size, device, seed=seed, inference_batch_size=inference_batch_size)
