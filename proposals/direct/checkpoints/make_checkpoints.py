"""Train the committed checkpoints of the direct policies (what `paco run table3` loads).

    python proposals/direct/checkpoints/make_checkpoints.py --demos DEMOS [--policies dp act octo openvla]
           [--preset cpu] [--device auto] [--steps N] [--warmup-steps N] [--threads N] [--parallel]
           [--out proposals/direct/checkpoints]

DEMOS is a demonstrations directory of `paco train demos` (its train split trains, its val split is the
held-out set). For each policy this trains the preset (`proposals.direct.training.train`, seed 0) in
`OUT/runs/<policy>/` and writes next to this script:

* `<policy>.safetensors`: the evaluation weights (EMA for Diffusion Policy) with config, normaliser
  statistics and the training data's digest in the header;
* `<policy>.json`: the held-out action error against the mean-action predictor (`held_out`: raw MSE ratio,
  L1 ratio, per-dimension MSE ratio; see `training.evaluate_action_error`), parameters, steps, wall time,
  device, torch version, data digests and the command line;
* `<policy>_loss_curves.png`: the training curves.

`--parallel` trains the policies as concurrent processes (one GPU holds all four). A policy that does not
beat the mean-action predictor is written all the same: its JSON says so (`beats_mean_predictor`: raw MSE
ratio < 1; `well_below_mean_predictor`: < 0.5, the CI learning tests' bar).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from proposals.direct.base import POLICY_NAMES, PRESET_NAMES  # noqa: E402
from proposals.direct.training import train  # noqa: E402

WELL_BELOW = 0.5  # held-out MSE ratio under which a policy counts as learned (the CI learning tests' bar)


def _shards(demos: Path, split: str) -> list:
    manifest = json.loads((demos / "manifest.json").read_text())
    return [demos / name for name in manifest["splits"][split]["shards"]]


def train_one(policy: str, demos: Path, out: Path, preset: str, device: str, steps: int | None,
              warmup_steps: int | None = None) -> dict:
    run_dir = out / "runs" / policy
    overrides = {} if steps is None else {"steps": steps, "validate_every": max(1, steps // 5)}
    if warmup_steps is not None:
        overrides["warmup_steps"] = warmup_steps
    metrics = train(policy, _shards(demos, "train"), _shards(demos, "val"), preset, run_dir, seed=0, device=device,
                    overrides=overrides, progress=False)
    shutil.copyfile(run_dir / "policy.safetensors", out / f"{policy}.safetensors")
    shutil.copyfile(run_dir / "loss_curves.png", out / f"{policy}_loss_curves.png")
    held_out = metrics["held_out"]
    summary = {
        "policy": policy, "preset": preset, "steps": metrics["steps"], "batch_size": metrics["batch_size"],
        "parameters": metrics["parameters"], "scale_factor": metrics["scale_factor"],
        "train_seconds": round(metrics["train_seconds"], 1), "device": metrics["device"],
        "torch": metrics["torch"], "threads": metrics["threads"],
        "train_episodes": metrics["train_episodes"], "train_steps_in_data": metrics["train_steps_in_data"],
        "held_out_steps_in_data": metrics["held_out_steps_in_data"],
        "held_out": {k: held_out[k] for k in ("next_action_mse", "mean_predictor_mse", "mse_ratio", "next_action_l1",
                                              "mean_predictor_l1", "l1_ratio", "per_dim_mse_ratio",
                                              "next_action_mse_per_dim", "mean_predictor_mse_per_dim",
                                              "executed_chunk_mse", "mean_predictor_chunk_mse", "windows")},
        "beats_mean_predictor": bool(held_out["mse_ratio"] < 1.0),
        "well_below_mean_predictor": bool(held_out["mse_ratio"] < WELL_BELOW),
        "train_data_sha256": metrics["train_data_sha256"], "val_data_sha256": metrics["val_data_sha256"],
        "checkpoint_bytes": metrics["checkpoint_bytes"], "evaluated_weights": metrics["evaluated_weights"],
        "command": " ".join(["python", "proposals/direct/checkpoints/make_checkpoints.py", "--demos", str(demos),
                             "--policies", policy, "--preset", preset, "--device", device]
                            + ([] if steps is None else ["--steps", str(steps)])
                            + ([] if warmup_steps is None else ["--warmup-steps", str(warmup_steps)])),
    }
    (out / f"{policy}.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", type=Path, required=True, help="a `paco train demos` directory")
    parser.add_argument("--policies", nargs="+", choices=POLICY_NAMES, default=list(POLICY_NAMES))
    parser.add_argument("--preset", choices=PRESET_NAMES, default="cpu")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--steps", type=int, help="override the preset's optimiser steps (validation: 5 times)")
    parser.add_argument("--warmup-steps", type=int, help="override the preset's learning-rate warm-up steps")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    parser.add_argument("--parallel", action="store_true", help="one process per policy, concurrently")
    parser.add_argument("--out", type=Path, default=HERE)
    args = parser.parse_args(argv)
    if not (args.demos / "manifest.json").is_file():
        parser.error(f"argument --demos: {str(args.demos)!r} has no manifest.json (record one with `paco train demos`)")
    if args.steps is not None and args.steps < 1:
        parser.error(f"argument --steps: must be an integer >= 1, got {args.steps}")
    if args.warmup_steps is not None and args.warmup_steps < 0:
        parser.error(f"argument --warmup-steps: must be an integer >= 0, got {args.warmup_steps}")
    if args.threads is not None:
        if args.threads < 1:
            parser.error(f"argument --threads: must be an integer >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.parallel and len(args.policies) > 1:
        common = ["--demos", str(args.demos), "--preset", args.preset, "--device", args.device, "--out", str(args.out)]
        common += [] if args.steps is None else ["--steps", str(args.steps)]
        common += [] if args.warmup_steps is None else ["--warmup-steps", str(args.warmup_steps)]
        common += [] if args.threads is None else ["--threads", str(args.threads)]
        processes = [subprocess.Popen([sys.executable, __file__, "--policies", policy] + common)
                     for policy in args.policies]
        return max(process.wait() for process in processes)
    for policy in args.policies:
        summary = train_one(policy, args.demos, args.out, args.preset, args.device, args.steps, args.warmup_steps)
        held_out = summary["held_out"]
        print(f"{policy}: {summary['parameters']} parameters, {summary['steps']} steps in {summary['train_seconds']} s "
              f"on {summary['device']}; held-out MSE {held_out['mse_ratio']:.3f}x the mean-action predictor's "
              f"(per dimension {held_out['per_dim_mse_ratio']:.3f}x, L1 {held_out['l1_ratio']:.3f}x)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
