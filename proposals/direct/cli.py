"""Command line of the direct learned-action policies (to be hooked under `paco train`).

    train dp|act|octo|openvla --data SHARD... --val SHARD... --out DIR [--seed N] [--config ci|cpu|gpu]
          [--device auto|cpu|cuda[:i]] [--steps N] [--batch-size N] [--warmup-steps N] [--validate-every N]
          [--threads N] [--quiet]
    synthetic --out DIR [--train-episodes N] [--val-episodes N] [--seed N] [--image-size N] [--format npz|safetensors]
    demos --out DIR [--train N] [--val N] [--test N] [--seed N] [--chunk N] [--quiet]
          (successful oracle-shielded trials of the three families with the cameras on: `engine.record_demonstrations`)

`paco train dp|act|octo|openvla ...` is `train ...` here and `paco train demos ...` is `demos ...`
(`experiments.cli`); `--data`/`--val` also take a demonstrations directory, read as its train / val split.

`main(argv) -> int`. Bad arguments exit with status 2 and a message naming the option and its limit
(argparse's own format: "argument --seed: must be an integer in [0, 2^63), got -1").
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from proposals.direct.base import POLICY_NAMES, PRESET_NAMES
from proposals.direct.data import SHARD_SUFFIXES
from proposals.direct.engine import DemoSettings, demo_shards, record_demonstrations
from proposals.direct.synthetic import SyntheticTask, write_synthetic_shards
from proposals.direct.training import train

SEED_LIMIT = 2 ** 63


def _integer(low: int, high: int | None = None, high_text: str | None = None):
    def parse(text: str) -> int:
        limit = f"[{low}, {high_text or high})" if high is not None else f">= {low}"
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be an integer {limit}, got {text!r}") from None
        if value < low or (high is not None and value >= high):
            raise argparse.ArgumentTypeError(f"must be an integer {'in ' if high is not None else ''}{limit}, "
                                             f"got {value}")
        return value
    return parse


def _shard(text: str) -> Path:
    path = Path(text)
    if path.suffix not in SHARD_SUFFIXES:
        raise argparse.ArgumentTypeError(f"a shard must end in one of {SHARD_SUFFIXES}, got {text!r}")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"shard {text!r} does not exist")
    return path


def _shard_or_demos(text: str):
    path = Path(text)
    if path.is_dir():
        if not (path / "manifest.json").is_file():
            raise argparse.ArgumentTypeError(f"{text!r} is a directory without a demonstrations manifest.json")
        return path
    return _shard(text)


def _device(text: str) -> str:
    if text in ("auto", "cpu") or text == "cuda" or (text.startswith("cuda:") and text[5:].isdigit()):
        return text
    raise argparse.ArgumentTypeError(f"must be auto, cpu, cuda or cuda:<index>, got {text!r}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="paco train", description="Train and test the direct learned-action "
                                     "policies (OpenVLA action tokens, Diffusion Policy, ACT, Octo).")
    commands = parser.add_subparsers(dest="command", required=True)
    # `paco train dp ...` reaches here as `train dp ...`: its usage line is that of `paco train`
    train = commands.add_parser("train", prog="paco train", help="train one policy on demonstration shards")
    train.add_argument("policy", choices=POLICY_NAMES)
    train.add_argument("--data", nargs="+", required=True, type=_shard_or_demos, metavar="SHARD",
                       help="training shards, or a demonstrations directory (its train split)")
    train.add_argument("--val", nargs="+", required=True, type=_shard_or_demos, metavar="SHARD",
                       help="held-out shards, or a demonstrations directory (its val split)")
    train.add_argument("--out", required=True, type=Path, help="output directory (checkpoint, curves, metrics)")
    train.add_argument("--seed", type=_integer(0, SEED_LIMIT, "2^63"), default=0)
    train.add_argument("--config", choices=PRESET_NAMES, default="ci",
                       help="ci: < 1 min on 2 CPU cores; cpu: < 1 h on 2 cores; gpu: < 10 min on one H100")
    train.add_argument("--device", type=_device, default="auto")
    train.add_argument("--steps", type=_integer(1), help="override the preset's optimiser steps")
    train.add_argument("--batch-size", type=_integer(1), help="override the preset's batch size")
    train.add_argument("--warmup-steps", type=_integer(0), help="override the preset's learning-rate warm-up steps")
    train.add_argument("--validate-every", type=_integer(1), help="override the preset's validation interval")
    train.add_argument("--threads", type=_integer(1, 1025, "1024]"), help="torch CPU threads (default: torch's)")
    train.add_argument("--quiet", action="store_true", help="no progress bar")
    synthetic = commands.add_parser("synthetic", help="write synthetic demonstration shards (tests, smoke runs)")
    synthetic.add_argument("--out", required=True, type=Path)
    synthetic.add_argument("--train-episodes", type=_integer(1), default=240)
    synthetic.add_argument("--val-episodes", type=_integer(1), default=60)
    synthetic.add_argument("--seed", type=_integer(0, SEED_LIMIT, "2^63"), default=0)
    synthetic.add_argument("--image-size", type=_integer(8, 257, "256]"), default=32)
    synthetic.add_argument("--format", choices=("npz", "safetensors"), default="npz")
    demos = commands.add_parser("demos", help="record oracle demonstrations of the families (cameras on)")
    demos.add_argument("--out", required=True, type=Path)
    demos.add_argument("--train", type=_integer(0, 10**6 + 1, "10^6]"), default=96, help="trials (not episodes)")
    demos.add_argument("--val", type=_integer(0, 10**6 + 1, "10^6]"), default=24)
    demos.add_argument("--test", type=_integer(0, 10**6 + 1, "10^6]"), default=24)
    demos.add_argument("--seed", type=_integer(0, 2**32, "2^32"), default=2027)
    demos.add_argument("--chunk", type=_integer(1, 4097, "4096]"), default=48)
    demos.add_argument("--quiet", action="store_true")
    return parser


def _expand(paths, split: str) -> list:
    expanded = []
    for path in paths:
        expanded += demo_shards(path, split) if path.is_dir() else [path]
    return expanded


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.out.exists() and not args.out.is_dir():
        parser.error(f"argument --out: {str(args.out)!r} exists and is not a directory")
    if args.command == "synthetic":
        train_paths, val_paths = write_synthetic_shards(
            args.out, train_episodes=args.train_episodes, val_episodes=args.val_episodes, seed=args.seed,
            task=SyntheticTask(image_size=args.image_size), suffix=f".{args.format}")
        print(json.dumps({"train": [str(p) for p in train_paths], "val": [str(p) for p in val_paths]}, indent=2))
        return 0
    if args.command == "demos":
        manifest = record_demonstrations(args.out, DemoSettings(
            trials={"train": args.train, "val": args.val, "test": args.test}, seed=args.seed, chunk=args.chunk),
            progress=not args.quiet)
        print(json.dumps({split: {k: v for k, v in info.items() if k != "shards"}
                          for split, info in manifest["splits"].items()}, indent=2))
        return 0
    args.data, args.val = _expand(args.data, "train"), _expand(args.val, "val")
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        parser.error(f"argument --device: {args.device} was asked for but torch sees no CUDA device")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    overrides = {k: v for k, v in (("steps", args.steps), ("batch_size", args.batch_size),
                                   ("warmup_steps", args.warmup_steps), ("validate_every", args.validate_every))
                 if v is not None}
    metrics = train(args.policy, args.data, args.val, args.config, args.out, seed=args.seed, device=args.device,
                    overrides=overrides, progress=not args.quiet)
    held_out = metrics["held_out"]
    print(json.dumps({"policy": metrics["policy"], "preset": metrics["preset"], "parameters": metrics["parameters"],
                      "scale_factor": metrics["scale_factor"], "train_seconds": round(metrics["train_seconds"], 1),
                      "held_out_next_action_mse": held_out["next_action_mse"],
                      "mean_predictor_mse": held_out["mean_predictor_mse"], "mse_ratio": held_out["mse_ratio"],
                      "checkpoint": metrics["checkpoint"], "checkpoint_bytes": metrics["checkpoint_bytes"]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
