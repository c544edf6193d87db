"""The proposal model's training data from the engine: seeded rollouts of the semantic families with the camera.

    paco data proposal --out DIR [--train 8] [--val 2] [--test 2] [--test-paraphrase 2]
                       [--test-combination 2] [--seed 2026] [--size 32] [--rate-hz 10] [--chunk 64]
                       [--embedding minilm|bag-of-words]
    (the same as python -m proposals.vla.generate ...)

Owns `generate(out_dir, plan, ...)` and its command line. Each rollout of `rows.plan_rollouts(plan)` (the
counts are instances per family and difficulty and split; a paired counterfactual adds a second rollout of
the same geometry) runs in `envs.families.family_config(camera=RolloutCamera(size, size, rate_hz))` through
`envs.rollout.make_batch_rollout(env, rows.collection_source(), record_frames=True)`: one compiled batch of
`chunk` rollouts (the last one padded), each with its `DriverSettings` and the rollout key
`fold_in(key(seed), rollout id)`. Every camera tick's full observation becomes one row
(`rows.rows_from_ticks`: sensed inputs through the deployed source's own adapter, labels from the truth and
the oracle's proposal function), one shard per chunk, then `manifest.json` with the camera geometry the slot
pixels were projected with, the plan, the embedding and, per split and driver, the rollouts' task success.
Deterministic from the seed (the same plan, keys and rows; the shards' bytes depend only on them).

The instruction embedding: "minilm" is the frozen all-MiniLM-L6-v2 (`proposals.sentence_embeddings`, each
distinct text encoded once; needs the `learn` extra), what the committed checkpoint is trained on;
"bag-of-words" is the SYNTHETIC stand-in of `synthetic.synthetic_sentence_embedding` (fixed random word
vectors), for tests that must not load the 84 MB model. The manifest says which, the checkpoint copies it,
and the closed-loop evaluation embeds its instructions the same way.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from envs import language
from envs.camera import RolloutCamera
from envs.families import family_config, stack_instances, with_embeddings
from envs.insertion import InsertionEnv
from envs.rollout import make_batch_rollout
from envs.scene import camera_mounts
from proposals.sentence_embeddings import SentenceEmbeddings
from proposals.vla.checkpoint import DEFAULT_CHECKPOINT, read_metadata
from proposals.vla.config import TOKEN_LENGTH, VLAConfig
from proposals.vla.data import Resolution, SPLITS, write_manifest, write_shard
from proposals.vla.geometry import camera_geometry_from_mounts, geometry_to_dict
from proposals.vla.rows import DRIVERS, PlanSettings, collection_source, plan_rollouts, rows_from_ticks, stack_drivers
from proposals.vla.synthetic import synthetic_sentence_embedding

EMBEDDINGS = ("minilm", "bag-of-words")


def embedder(kind: str):
    """texts -> (N, 384) float32 for an embedding kind of `EMBEDDINGS`."""
    if kind == "minilm":
        return SentenceEmbeddings().embed
    if kind == "bag-of-words":
        return lambda texts: synthetic_sentence_embedding(
            np.stack([language.tokenize(text, TOKEN_LENGTH) for text in texts]))
    raise ValueError(f"embedding must be one of {EMBEDDINGS}, got {kind!r}")


def checkpoint_camera(checkpoint=None) -> RolloutCamera:
    """The rollout camera a checkpoint (default the committed one) was trained with: its views' size and the
    camera rate of its data. A sweep that runs the "paco-vla" source needs
    `family_config(camera=checkpoint_camera())`."""
    metadata = read_metadata(DEFAULT_CHECKPOINT if checkpoint is None else checkpoint)
    config = VLAConfig.from_json(metadata["config"])
    (height, width), wrist = config.overview_size, config.wrist_size
    if wrist != (height, width):
        raise ValueError(f"the rollout camera renders both views at one size; the checkpoint has overview "
                         f"{config.overview_size} and wrist {wrist}")
    return RolloutCamera(width=width, height=height, rate_hz=float(json.loads(metadata.get("camera_rate_hz", "10"))))


def checkpoint_embedder(checkpoint=None):
    """texts -> (N, 384): the instruction embedding a checkpoint (default the committed one) was trained
    with; fill a batch's with `envs.families.with_embeddings(params, texts, checkpoint_embedder())`."""
    return embedder(read_metadata(DEFAULT_CHECKPOINT if checkpoint is None else checkpoint).get("embedding", "minilm"))


def camera_env(size: int, rate_hz: float) -> tuple:
    """(InsertionEnv of the families with the rollout camera, its nominal `CameraGeometry`)."""
    config = family_config(camera=RolloutCamera(width=size, height=size, rate_hz=rate_hz))
    geometry = camera_geometry_from_mounts(*camera_mounts(config.scene), overview_size=(size, size),
                                           wrist_size=(size, size))
    return InsertionEnv(config), geometry


def task_batch(plans, embed, seed: int):
    """(TaskParams batch with embeddings, rollout keys) of planned rollouts."""
    params = with_embeddings(stack_instances([plan.task for plan in plans]), [plan.task.text for plan in plans], embed)
    ids = jnp.asarray([plan.rollout for plan in plans], jnp.uint32)
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(ids)
    return jax.tree.map(jnp.asarray, params), keys


def _padded(plans: list, size: int) -> list:
    return plans + [plans[-1]] * (size - len(plans))


def generate(out_dir, plan: PlanSettings = PlanSettings(), *, size: int = 32, rate_hz: float = 10.0,
             chunk: int = 64, embedding: str = "minilm", num_steps: int | None = None,
             progress: bool = True) -> dict:
    """Write the data set of `plan` into `out_dir` (see the module docstring); its manifest as a dict.
    `num_steps` shortens every rollout (default: the families' whole trial)."""
    if not (isinstance(chunk, int) and chunk >= 1):
        raise ValueError(f"chunk must be an integer >= 1, got {chunk!r}")
    out_dir = Path(out_dir)
    if out_dir.exists() and any(out_dir.glob("*.npz")):
        raise ValueError(f"{out_dir} already holds shards; choose an empty folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    embed = embedder(embedding)
    env, geometry = camera_env(size, rate_hz)
    resolution = Resolution((size, size), (size, size))
    plans = plan_rollouts(plan)
    if not plans:
        raise ValueError("the plan has no rollouts (every split count is 0)")
    rollout = make_batch_rollout(env, collection_source(), record_frames=True, num_steps=num_steps)
    entries, counts = [], {split: 0 for split in SPLITS}
    outcomes = {}  # (split, driver) -> [successes, rollouts]
    started = time.perf_counter()
    bar = tqdm(total=len(plans), desc="proposal data", unit="rollout", disable=not progress, dynamic_ncols=True,
               file=sys.stderr)
    for index, start in enumerate(range(0, len(plans), chunk)):
        part = plans[start:start + chunk]
        batch = _padded(part, chunk)
        params, keys = task_batch(batch, embed, plan.seed)
        drivers = jax.tree.map(jnp.asarray, stack_drivers(batch))
        outcome, _, ticks = rollout(params, keys, drivers)
        ticks = jax.tree.map(lambda x: np.asarray(x)[:len(part)], ticks)
        rows = rows_from_ticks(ticks, geometry, instance=np.asarray([p.instance for p in part]),
                               split=np.asarray([p.split for p in part]))
        entries.append(write_shard(out_dir / f"rollouts-{index:04d}.npz", rows, resolution))
        for split in SPLITS:
            counts[split] += int(np.sum(rows["split"] == split))
        success = np.asarray(outcome.success)[:len(part)]
        for plan_item, ok in zip(part, success):
            key = f"{plan_item.split}/{DRIVERS[int(plan_item.driver.driver)]}"
            tally = outcomes.setdefault(key, [0, 0])
            tally[0] += int(ok)
            tally[1] += 1
        bar.update(len(part))
        bar.set_postfix(rows=sum(counts.values()))
    bar.close()
    seconds = time.perf_counter() - started
    counts = {split: n for split, n in counts.items() if n}
    source = (f"proposals.vla.generate(plan={dataclasses.asdict(plan)}, size={size}, rate_hz={rate_hz}, "
              f"chunk={chunk}, embedding={embedding!r})")
    extra = {"embedding": embedding, "plan": dataclasses.asdict(plan), "rollouts": len(plans),
             "rate_hz": rate_hz, "num_steps": num_steps or env.config.max_steps, "task_success": {k: {"success": v[0], "rollouts": v[1]} for k, v in outcomes.items()},
             "seconds": round(seconds, 1), "platform": jax.default_backend()}
    write_manifest(out_dir, entries, resolution, counts, synthetic=False, source=source,
                   camera_geometry=geometry_to_dict(geometry), extra=extra)
    return json.loads((out_dir / "manifest.json").read_text())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="paco data proposal", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", required=True, type=Path, help="an empty folder for the shards and manifest")
    for split, default in PlanSettings().instances:
        parser.add_argument(f"--{split.replace('_', '-')}", type=int, default=default, dest=split,
                            help=f"{split} instances per family and difficulty (default {default})")
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--size", type=int, default=32, help="both views' width and height (pixels)")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="camera rate: one row per tick")
    parser.add_argument("--chunk", type=int, default=64, help="rollouts per compiled batch (and per shard)")
    parser.add_argument("--embedding", default="minilm", choices=EMBEDDINGS)
    parser.add_argument("--families", default=None, help="comma-separated subset of the families")
    args = parser.parse_args(argv)
    options = {"instances": tuple((split, getattr(args, split)) for split, _ in PlanSettings().instances),
               "seed": args.seed}
    if args.families:
        options["families"] = tuple(args.families.split(","))
    try:
        plan = PlanSettings(**options)
    except ValueError as error:
        parser.error(str(error))
    manifest = generate(args.out, plan, size=args.size, rate_hz=args.rate_hz, chunk=args.chunk,
                        embedding=args.embedding)
    print(json.dumps({key: manifest[key] for key in ("counts", "task_success", "seconds", "digest")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
