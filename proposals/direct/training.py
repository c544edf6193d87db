"""Training of the direct policies: `train(policy_name, train_shards, val_shards, settings, out_dir)`.

Owns `train`, `resolve_settings`, `evaluate_action_error` and the run's outputs in `out_dir`:

* `policy.safetensors`: the evaluation weights (the EMA weights where the settings say so) with the
  normalisation statistics and, in the header, config, data shape, preset, seed and the training data's
  SHA-256 digest (`checkpoint.py`);
* `config.json`: the same in readable form plus the settings and the shard lists;
* `metrics.json`: what `train` returns;
* `loss_curves.csv` and `loss_curves.png`: training loss (mean over each validation interval), held-out
  loss and held-out action MSE at every validation, with the mean-action predictor's MSE for reference.

The recipe: seeded (Python, numpy, torch, and a torch.Generator for batch sampling and diffusion noise);
anchors (current steps) drawn uniformly from all training steps; AdamW (torch.optim) with weight decay on
matrices and convolution kernels only (not on biases, norms and embeddings' 1-D parameters), a linear
warm-up then the preset's schedule (constant, cosine to zero, or inverse square root), optional gradient
clipping and EMA; tqdm progress bar.

Held-out action error: for every evaluated held-out step, the action the runner would execute first from
one query (the chunk's `execution.chunk_offset` entry) against the demonstrated action, in action units
(m, rad): MSE and L1 averaged over the 6 dimensions; the same for a predictor that always outputs the mean
training action; each dimension's MSE over the mean predictor's on that dimension, averaged over the six
(`per_dim_mse_ratio`: the raw ratio weighs metres and radians alike, so on the engine's demonstrations it
mostly measures the first period's rotation); and the error over the executed part of the chunk (ensemble:
the whole chunk).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Sequence

import torch

from proposals.direct.base import PRESET_NAMES, DirectPolicy, TrainSettings, policy_class, preset
from proposals.direct.checkpoint import save_checkpoint
from proposals.direct.common import ExponentialMovingAverage, resolve_device, seed_everything
from proposals.direct.data import DemonstrationSet, WindowSpec, shard_digest

CHECKPOINT_NAME = "policy.safetensors"


def resolve_settings(policy_name: str, settings, overrides: dict | None = None):
    """(model config, TrainSettings) from a preset name or an explicit (config, TrainSettings) pair, with
    TrainSettings fields replaced by `overrides`."""
    cls = policy_class(policy_name)
    if isinstance(settings, str):
        model_config, train_settings = preset(policy_name, settings)
    elif isinstance(settings, tuple) and len(settings) == 2:
        model_config, train_settings = settings
    else:
        raise TypeError(f"settings must be a preset name {PRESET_NAMES} or a (config, TrainSettings) pair, "
                        f"got {type(settings).__name__}")
    if not isinstance(model_config, cls.config_class) or not isinstance(train_settings, TrainSettings):
        raise TypeError(f"settings for {policy_name!r} must be ({cls.config_class.__name__}, TrainSettings)")
    if overrides:
        unknown = sorted(set(overrides) - {f.name for f in dataclasses.fields(TrainSettings)})
        if unknown:
            raise ValueError(f"unknown TrainSettings fields in overrides: {unknown}")
        train_settings = dataclasses.replace(train_settings, **overrides)
    return model_config, train_settings


def _held_out_anchors(dataset: DemonstrationSet, count: int) -> torch.Tensor:
    """`count` held-out steps spread evenly over the set (all of them if fewer): the same every call."""
    total = dataset.num_steps
    if count >= total:
        return torch.arange(total, device=dataset.device)
    return torch.linspace(0, total - 1, count, device=dataset.device).round().to(torch.int64)


@torch.no_grad()
def evaluate_action_error(policy: DirectPolicy, dataset: DemonstrationSet, anchors: torch.Tensor,
                          mean_action: torch.Tensor, seed: int, batch_size: int = 256) -> dict:
    """Held-out loss and action errors of `policy` and of the mean-action predictor at `anchors`."""
    was_training = policy.training
    policy.eval()
    generator = torch.Generator(device=dataset.device).manual_seed(seed)
    execution = policy.execution
    chunk_length = execution.executed_steps if execution.mode == "receding" else policy.window_spec.action_count
    chunk_spec = WindowSpec(observation_horizon=1, action_offset=0, action_count=chunk_length)
    sums = dict.fromkeys(("loss", "mse", "l1", "mean_mse", "mean_l1", "chunk_mse", "mean_chunk_mse",
                          "chunk_count"), 0.0)
    per_dim = torch.zeros_like(mean_action)
    mean_per_dim = torch.zeros_like(mean_action)
    for start in range(0, anchors.numel(), batch_size):
        batch_anchors = anchors[start:start + batch_size]
        batch = dataset.window(batch_anchors, policy.window_spec)
        loss, _ = policy.loss(batch, generator)
        sums["loss"] += float(loss) * batch_anchors.numel()
        chunk = policy.predict_chunk(batch.observation, generator)
        predicted = chunk[:, execution.chunk_offset:execution.chunk_offset + chunk_length]
        truth = dataset.window(batch_anchors, chunk_spec)
        error = predicted[:, 0] - truth.actions[:, 0]
        mean_error = mean_action - truth.actions[:, 0]
        sums["mse"] += float(error.pow(2).mean(-1).sum())
        sums["l1"] += float(error.abs().mean(-1).sum())
        sums["mean_mse"] += float(mean_error.pow(2).mean(-1).sum())
        sums["mean_l1"] += float(mean_error.abs().mean(-1).sum())
        per_dim += error.pow(2).sum(0)
        mean_per_dim += mean_error.pow(2).sum(0)
        valid = truth.action_valid[:, :predicted.shape[1]]
        chunk_truth = truth.actions[:, :predicted.shape[1]]
        sums["chunk_mse"] += float((predicted - chunk_truth).pow(2).mean(-1)[valid].sum())
        sums["mean_chunk_mse"] += float((mean_action - chunk_truth).pow(2).mean(-1)[valid].sum())
        sums["chunk_count"] += float(valid.sum())
    policy.train(was_training)
    count = anchors.numel()
    return {
        "loss": sums["loss"] / count,
        "next_action_mse": sums["mse"] / count, "next_action_l1": sums["l1"] / count,
        "mean_predictor_mse": sums["mean_mse"] / count, "mean_predictor_l1": sums["mean_l1"] / count,
        "mse_ratio": sums["mse"] / max(sums["mean_mse"], 1e-30),
        "l1_ratio": sums["l1"] / max(sums["mean_l1"], 1e-30),
        "next_action_mse_per_dim": (per_dim / count).tolist(),
        "mean_predictor_mse_per_dim": (mean_per_dim / count).tolist(),
        # Each dimension's MSE over the mean predictor's on that dimension, averaged over the 6: the raw
        # ratio above weighs m and rad alike and is dominated by the largest-variance dimensions.
        "per_dim_mse_ratio": float((per_dim / mean_per_dim.clamp(min=1e-30)).mean()),
        "executed_chunk_mse": sums["chunk_mse"] / max(sums["chunk_count"], 1.0),
        "mean_predictor_chunk_mse": sums["mean_chunk_mse"] / max(sums["chunk_count"], 1.0),
        "windows": count,
    }


def _parameter_groups(policy: DirectPolicy, weight_decay: float):
    decayed = [p for p in policy.parameters() if p.ndim >= 2]
    undecayed = [p for p in policy.parameters() if p.ndim < 2]
    return [{"params": decayed, "weight_decay": weight_decay}, {"params": undecayed, "weight_decay": 0.0}]


def _write_curves(out_dir: Path, rows: list[dict], mean_predictor_mse: float, title: str) -> None:
    with open(out_dir / "loss_curves.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    steps = [r["step"] for r in rows]
    figure, (losses, errors) = plt.subplots(1, 2, figsize=(10, 4))
    losses.plot(steps, [r["train_loss"] for r in rows], label="train (interval mean)")
    losses.plot(steps, [r["val_loss"] for r in rows], label="held-out")
    losses.set_xlabel("optimiser step")
    losses.set_ylabel("training objective")
    losses.legend()
    errors.semilogy(steps, [r["val_action_mse"] for r in rows], label="policy")
    errors.axhline(mean_predictor_mse, color="grey", linestyle="--", label="mean-action predictor")
    errors.set_xlabel("optimiser step")
    errors.set_ylabel("held-out next-action MSE (m^2, rad^2)")
    errors.legend()
    figure.suptitle(title)
    figure.tight_layout()
    figure.savefig(out_dir / "loss_curves.png", dpi=100)
    plt.close(figure)


def train(policy_name: str, train_shards: Sequence, val_shards: Sequence, settings="ci", out_dir=".", *,
          seed: int | None = None, device: str | None = None, overrides: dict | None = None,
          progress: bool = True, preset_name: str | None = None) -> dict:
    """Train one policy, save its checkpoint and curves in `out_dir`, return its metrics (see the module doc).

    `settings`: a preset name ("ci", "cpu", "gpu") or a (config, TrainSettings) pair; `seed` and `device`
    override the settings' own; `overrides` replaces other TrainSettings fields (e.g. {"steps": 100})."""
    from tqdm import tqdm
    if isinstance(settings, str):
        preset_name = settings
    overrides = dict(overrides or {})
    if seed is not None:
        overrides["seed"] = seed
    if device is not None:
        overrides["device"] = device
    model_config, train_settings = resolve_settings(policy_name, settings, overrides)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise NotADirectoryError(f"out_dir {str(out_dir)!r} exists and is not a directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    seed_everything(train_settings.seed)
    run_device = resolve_device(train_settings.device)
    train_set = DemonstrationSet.from_shards(train_shards, device=run_device)
    val_set = DemonstrationSet.from_shards(val_shards, device=run_device)
    if dataclasses.replace(val_set.shape, vocabulary_size=0) != dataclasses.replace(train_set.shape, vocabulary_size=0):
        raise ValueError(f"the validation shards' shape {val_set.shape} differs from the training shards' "
                         f"{train_set.shape}")
    shape = dataclasses.replace(train_set.shape, vocabulary_size=max(train_set.shape.vocabulary_size,
                                                                      val_set.shape.vocabulary_size))
    policy = policy_class(policy_name)(model_config, shape).to(run_device)
    policy.fit_normalisers(train_set)
    policy.train()
    optimiser = torch.optim.AdamW(_parameter_groups(policy, train_settings.weight_decay),
                                  lr=train_settings.learning_rate, betas=train_settings.betas)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimiser, train_settings.learning_rate_factor)
    ema = (ExponentialMovingAverage(policy, train_settings.ema_power, train_settings.ema_max_decay)
           if train_settings.ema else None)
    evaluated = lambda: ema.averaged if ema is not None else policy
    generator = torch.Generator(device=run_device).manual_seed(train_settings.seed)
    mean_action = train_set.action.mean(0)
    periodic_anchors = _held_out_anchors(val_set, train_settings.validation_windows)
    spec = policy.window_spec

    rows, interval_losses = [], []
    loop_started, loop_cpu_started = time.perf_counter(), time.process_time()
    bar = tqdm(range(train_settings.steps), desc=f"train {policy_name}", disable=not progress, dynamic_ncols=True)
    for step in bar:
        anchors = torch.randint(0, train_set.num_steps, (train_settings.batch_size,), generator=generator,
                                device=run_device)
        loss, _ = policy.loss(train_set.window(anchors, spec), generator)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"{policy_name}: the training loss became {float(loss)} at step {step}")
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        if train_settings.grad_clip_norm is not None:
            torch.nn.utils.clip_grad_norm_(policy.parameters(), train_settings.grad_clip_norm)
        optimiser.step()
        scheduler.step()
        if ema is not None:
            ema.update(policy)
        interval_losses.append(float(loss.detach()))
        done = step + 1
        if done % train_settings.validate_every == 0 or done == train_settings.steps:
            held_out = evaluate_action_error(evaluated(), val_set, periodic_anchors, mean_action,
                                             seed=train_settings.seed + 1)
            rows.append({"step": done, "train_loss": sum(interval_losses) / len(interval_losses),
                         "learning_rate": optimiser.param_groups[0]["lr"], "val_loss": held_out["loss"],
                         "val_action_mse": held_out["next_action_mse"], "val_action_l1": held_out["next_action_l1"],
                         "mean_predictor_mse": held_out["mean_predictor_mse"],
                         "elapsed_s": time.perf_counter() - loop_started})
            interval_losses = []
            bar.set_postfix(loss=f"{rows[-1]['train_loss']:.4f}", val=f"{held_out['loss']:.4f}",
                            mse_ratio=f"{held_out['mse_ratio']:.3f}")
    train_seconds = time.perf_counter() - loop_started
    train_cpu_seconds = time.process_time() - loop_cpu_started
    bar.close()

    final_policy = evaluated()
    final = evaluate_action_error(final_policy, val_set, _held_out_anchors(val_set, train_settings.final_validation_windows),
                                  mean_action, seed=train_settings.seed + 2)
    digest = shard_digest(train_shards)
    checkpoint = save_checkpoint(final_policy, out_dir / CHECKPOINT_NAME, extra_metadata={
        "preset": preset_name or "custom", "seed": str(train_settings.seed), "train_data_sha256": digest,
        "train_settings": dataclasses.asdict(train_settings)})
    metrics = {
        "policy": policy_name, "preset": preset_name or "custom", "seed": train_settings.seed,
        "device": str(run_device), "torch": torch.__version__, "threads": torch.get_num_threads(),
        "parameters": policy.parameter_count(), "original_parameters": policy.original_parameters,
        "scale_factor": policy.scale_factor(), "original_description": policy.original_description,
        "steps": train_settings.steps, "batch_size": train_settings.batch_size,
        "train_seconds": train_seconds, "train_cpu_seconds": train_cpu_seconds, "total_seconds": time.perf_counter() - started,
        "train_steps_in_data": train_set.num_steps, "train_episodes": train_set.num_episodes,
        "held_out_steps_in_data": val_set.num_steps, "held_out": final,
        "final_train_loss": rows[-1]["train_loss"], "checkpoint": str(checkpoint),
        "checkpoint_bytes": checkpoint.stat().st_size, "train_data_sha256": digest,
        "val_data_sha256": shard_digest(val_shards), "evaluated_weights": "ema" if ema is not None else "trained",
    }
    (out_dir / "config.json").write_text(json.dumps({
        "policy": policy_name, "preset": preset_name or "custom", "model_config": dataclasses.asdict(model_config),
        "train_settings": dataclasses.asdict(train_settings), "data_shape": dataclasses.asdict(shape),
        "data_metadata": dataclasses.asdict(train_set.metadata), "train_shards": [str(p) for p in train_shards],
        "val_shards": [str(p) for p in val_shards], "train_data_sha256": digest,
        "execution": dataclasses.asdict(policy.execution), "window": dataclasses.asdict(spec)}, indent=2))
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    _write_curves(out_dir, rows, final["mean_predictor_mse"], f"{policy_name} ({preset_name or 'custom'}, "
                  f"{policy.parameter_count() / 1e6:.2f}M parameters)")
    if not all(math.isfinite(v) for v in (final["next_action_mse"], final["loss"])):
        raise FloatingPointError(f"{policy_name}: non-finite held-out metrics {final}")
    return metrics
