"""Training of the proposal model: `train(data_dir, out_dir, preset_name, ...)` and its command line.

    paco train proposal --data DIR --out DIR [--config tiny|cpu|gpu] [--seed 2026] [--steps N]
                        [--device cpu|cuda] [--batch-size B] [--threads T]
    (the same as python -m proposals.vla.train ...)

Owns `train`, `run_validation`, `git_revision`, `machine_description` and the run's outputs in `out_dir`:

* `model.safetensors`: the final weights with, in the header, the model config, the data digest (sha256
  over the shards' sha256s), the git revision, the training time, the machine, the settings, the seed, the
  data's resolution, the manifest's camera geometry (where it has one) and the last validation metrics
  (`checkpoint.py`);
* `loss_curves.csv` / `loss_curves.png`: the training loss and its parts (means over each validation
  interval) and the held-out loss and metrics at every validation;
* `metrics.json`: what `train` returns.

The recipe (`config.TrainSettings`): seeded (torch's generator for initialisation, numpy's for batches);
AdamW (torch.optim) with weight decay on matrices and kernels only (`model.decay_groups`), linear warm-up
then cosine decay, gradient-norm clipping; epochs of shuffled minibatches of the train rows; validation
every `val_every` steps (and at the end) on held-out rows: the data's "val" split, or `val_fraction` of the
train instances, whole instances, where it has none. The image resolution is the data's (its manifest), the
rest of the network is the preset's. Progress is a tqdm bar.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from proposals.vla.checkpoint import save_checkpoint
from proposals.vla.config import PRESETS, TrainSettings, preset
from proposals.vla.data import ShardDataset, load_dataset
from proposals.vla.metrics import proposal_metrics
from proposals.vla.model import ProposalModel, decay_groups, proposal_loss, to_torch_inputs

CHECKPOINT_NAME = "model.safetensors"
REPOSITORY = Path(__file__).resolve().parents[2]


def git_revision() -> str:
    """HEAD of the repository this file is in, with "-dirty" if tracked files changed; "unknown: why"."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPOSITORY, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPOSITORY,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError) as error:
        return f"unknown: {error}"
    return head + ("-dirty" if dirty else "")


def machine_description(device: torch.device) -> str:
    accelerator = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    return (f"{platform.node()} {platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
            f"{accelerator}, torch {torch.__version__}, {torch.get_num_threads()} threads").replace("  ", " ")


def run_validation(model: ProposalModel, dataset: ShardDataset, rows: np.ndarray, settings: TrainSettings,
                   device: torch.device) -> dict:
    """Held-out loss parts and `metrics.proposal_metrics` over up to `val_batches` batches of `rows`."""
    model.eval()
    take = rows[:settings.val_batches * settings.batch_size]
    outputs, totals, parts_sum = [], 0.0, {}
    with torch.no_grad():
        for start in range(0, len(take), settings.batch_size):
            batch = to_torch_inputs(dataset.take(take[start:start + settings.batch_size]), device)
            out = model(batch)
            total, parts = proposal_loss(out, batch, settings.losses)
            size = len(batch["valid"])
            totals += float(total) * size
            for name, value in parts.items():
                parts_sum[name] = parts_sum.get(name, 0.0) + float(value) * size
            outputs.append({name: value.cpu().numpy() for name, value in out.items()})
    model.train()
    joined = {name: np.concatenate([o[name] for o in outputs]) for name in outputs[0]}
    labels = dataset.take(take, ("target_slot", "regime", "next_stage", "recovery", "valid", "shift"))
    metrics = proposal_metrics(joined, labels, dataset.arrays["port_present"][take])
    metrics["loss"] = totals / len(take)
    metrics.update({f"loss_{name}": value / len(take) for name, value in parts_sum.items()})
    return metrics


def _write_curves(out_dir: Path, rows: list, title: str) -> None:
    fields = sorted({key for row in rows for key in row}, key=lambda k: (k != "step", k))
    with open(out_dir / "loss_curves.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    steps = [row["step"] for row in rows]
    figure, (losses, scores) = plt.subplots(1, 2, figsize=(11, 4))
    for key, style in (("train_loss", "-"), ("val_loss", "--")):
        losses.plot(steps, [row.get(key, np.nan) for row in rows], style, label=key)
    for part in ("binding", "valid", "shift", "regime", "stage", "recovery"):
        losses.plot(steps, [row.get(f"train_loss_{part}", np.nan) for row in rows], ":", label=f"train {part}")
    losses.set_yscale("log")
    losses.set_xlabel("step")
    losses.set_title(f"{title}: loss")
    losses.legend(fontsize=7)
    for key in ("binding_accuracy", "regime_accuracy", "stage_accuracy", "valid_accuracy", "recovery_accuracy"):
        scores.plot(steps, [row.get(f"val_{key}", np.nan) for row in rows], label=key)
    scores.plot(steps, [row.get("val_binding_chance", np.nan) for row in rows], "k:", label="binding chance")
    scores.set_ylim(0, 1.02)
    scores.set_xlabel("step")
    scores.set_title("held-out")
    scores.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(out_dir / "loss_curves.png", dpi=110)
    plt.close(figure)


def train(data_dir, out_dir, preset_name: str = "tiny", *, seed: int = 2026, steps: int | None = None,
          device: str = "cpu", batch_size: int | None = None, threads: int | None = None,
          progress: bool = True) -> dict:
    """Train a model of preset `preset_name` on the shards of `data_dir`; write `out_dir` (module docstring).
    Returns the final validation metrics with `steps`, `training_seconds`, `checkpoint`, `data_digest`."""
    if device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device 'cuda' asked for, but torch sees no CUDA device")
    if threads is not None:
        torch.set_num_threads(int(threads))
    dataset = load_dataset(data_dir)
    config, settings = preset(preset_name, overview_size=dataset.resolution.overview,
                              wrist_size=dataset.resolution.wrist)
    overrides = {key: value for key, value in (("steps", steps), ("batch_size", batch_size)) if value is not None}
    if overrides:
        settings = dataclasses.replace(settings, **overrides)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch_device = torch.device(device)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    train_rows, val_rows = dataset.train_val_indices(settings.val_fraction, seed)
    if not np.any(dataset.arrays["frames_age_s"][train_rows] > 0):  # the simulator's rows: frames at their tick
        config = dataclasses.replace(config, use_frames_age=False)
    if len(train_rows) < settings.batch_size:
        raise ValueError(f"{len(train_rows)} train rows, fewer than one batch of {settings.batch_size}")
    val_rows = np.random.default_rng(seed + 1).permutation(val_rows)

    model = ProposalModel(config).to(torch_device)
    optimiser = torch.optim.AdamW(decay_groups(model, settings.weight_decay), lr=settings.learning_rate,
                                  betas=(0.9, 0.98))
    curves, interval, last_metrics = [], {}, {}
    started = time.perf_counter()
    batches = iter(())
    bar = tqdm(range(settings.steps), desc=f"vla {preset_name}", disable=not progress, dynamic_ncols=True,
               file=sys.stderr)
    for step in bar:
        batch = next(batches, None)
        if batch is None:
            batches = dataset.batches(train_rows, settings.batch_size, rng)
            batch = next(batches)
        for group in optimiser.param_groups:
            group["lr"] = settings.learning_rate_at(step)
        inputs = to_torch_inputs(batch, torch_device)
        total, parts = proposal_loss(model(inputs), inputs, settings.losses)
        optimiser.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), settings.grad_clip)
        optimiser.step()
        interval.setdefault("train_loss", []).append(total.item())
        for name, value in parts.items():
            interval.setdefault(f"train_loss_{name}", []).append(value.item())
        if (step + 1) % settings.val_every == 0 or step + 1 == settings.steps:
            row = {"step": step + 1, "lr": settings.learning_rate_at(step),
                   **{key: float(np.mean(values)) for key, values in interval.items()}}
            if len(val_rows):
                last_metrics = run_validation(model, dataset, val_rows, settings, torch_device)
                row.update({f"val_{key}": value for key, value in last_metrics.items()})
                bar.set_postfix(loss=f"{row['train_loss']:.3f}", val_bind=f"{last_metrics['binding_accuracy']:.2f}")
            curves.append(row)
            interval = {}
    seconds = time.perf_counter() - started
    _write_curves(out_dir, curves, f"{preset_name}, seed {seed}")
    metadata = {"data_digest": dataset.digest, "git_revision": git_revision(), "training_seconds": f"{seconds:.1f}",
                "machine": machine_description(torch_device), "preset": preset_name, "seed": seed,
                "settings": settings.to_dict(), "steps": settings.steps,
                "resolution": {"overview": list(dataset.resolution.overview), "wrist": list(dataset.resolution.wrist)},
                "synthetic_data": bool(dataset.manifest.get("synthetic", False)),
                "train_rows": int(len(train_rows)), "val_rows": int(len(val_rows)), "val_metrics": last_metrics,
                "embedding": dataset.manifest.get("embedding", "bag-of-words" if dataset.manifest.get("synthetic")
                                                  else "minilm")}
    if "camera_geometry" in dataset.manifest:
        metadata["camera_geometry"] = dataset.manifest["camera_geometry"]
    if "rate_hz" in dataset.manifest:
        metadata["camera_rate_hz"] = dataset.manifest["rate_hz"]
    checkpoint = save_checkpoint(model.state_dict(), config, out_dir / CHECKPOINT_NAME, metadata)
    result = {**last_metrics, "steps": settings.steps, "training_seconds": seconds, "checkpoint": str(checkpoint),
              "data_digest": dataset.digest, "train_rows": int(len(train_rows)), "val_rows": int(len(val_rows))}
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=1))
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="paco train proposal", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="a folder of shards (*.npz) and manifest.json")
    parser.add_argument("--out", required=True, help="where model.safetensors, curves and metrics go")
    parser.add_argument("--config", default="tiny", choices=sorted(PRESETS), help="the model/recipe preset")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--steps", type=int, default=None, help="replace the preset's step count")
    parser.add_argument("--batch-size", type=int, default=None, help="replace the preset's batch size")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (1 is fastest on a loaded shared CPU)")
    args = parser.parse_args(argv)
    result = train(args.data, args.out, args.config, seed=args.seed, steps=args.steps, device=args.device,
                   batch_size=args.batch_size, threads=args.threads)
    print(json.dumps({key: value for key, value in result.items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
