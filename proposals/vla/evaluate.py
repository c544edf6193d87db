"""Evaluation of a proposal-model checkpoint: on held-out rows, and closed loop against the oracle.

    paco eval proposal --data DIR [--checkpoint PATH] [--out DIR] [--split S ...]
    paco eval proposal --closed-loop [--checkpoint PATH] [--split test] [--instances 4] [--out DIR]
    (the same as python -m proposals.vla.evaluate ...)

Owns

* `evaluate(checkpoint, data_dir, split) -> dict`: `metrics.proposal_metrics` over every row of one split
  (binding, regime and stage accuracy, shift error in mm with its mean, 90th percentile and the zero-shift
  reference, abstain precision and recall, ...), plus the checkpoint's data digest and whether it matches
  the evaluated data's, `split`, `rows`; `evaluate_splits` does every held-out split of a data folder
  (val, test, test_paraphrase, test_combination: whichever have rows) and, where the manifest has the
  generator's plan, each family within them;
* `closed_loop(checkpoint, ...)`: the learned source ("paco-vla") and the oracle script on the same held-out
  family instances (valid instructions; `rows.plan_rollouts` with the split's language, no counterfactuals)
  with the same rollout keys, in the camera environment the checkpoint was trained with: task success per
  family with Wilson 95% intervals, and the exact McNemar test of the pair;
* `markdown(result)`: both as Markdown tables; the command writes `<out>/proposal_eval.json|.md` (held-out
  rows) and `<out>/proposal_closed_loop.json|.md`.

The resolution of the data (or of the closed-loop camera) must be the checkpoint's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import torch
from tqdm import tqdm

from envs import language
from envs.interface import ProposalSource, as_command, for_source
from envs.rollout import make_batch_rollout
from envs.tasks import DIFFICULTY_NAMES
from paco_jax.reporting import mcnemar_exact, paired_counts, wilson_interval
from proposals.oracle import oracle_source
from proposals.vla.checkpoint import DEFAULT_CHECKPOINT, read_metadata
from proposals.vla.data import LABEL_FIELDS, SPLITS, DataError, load_dataset
from proposals.vla.generate import camera_env, checkpoint_camera, embedder, task_batch
from proposals.vla.metrics import proposal_metrics
from proposals.vla.model import load_model, to_torch_inputs
from proposals.vla.rows import INSTANCE_STRIDE, PlanSettings, plan_rollouts
from proposals.vla.source import vla_source

HELD_OUT = ("val", "test", "test_paraphrase", "test_combination")
REPORTED = ("rows", "binding_accuracy", "binding_chance", "regime_accuracy", "stage_accuracy",
            "recovery_accuracy", "shift_error_mm_mean", "shift_error_mm_zero_mean", "shifted_error_mm_mean",
            "abstain_precision", "abstain_recall")


def _outputs(model, dataset, rows, device, batch_size):
    outputs = []
    with torch.no_grad():
        for start in range(0, len(rows), batch_size):
            batch = to_torch_inputs(dataset.take(rows[start:start + batch_size]), torch.device(device))
            outputs.append({name: value.cpu().numpy() for name, value in model(batch).items()})
    return {name: np.concatenate([o[name] for o in outputs]) for name in outputs[0]}


def _load(checkpoint, data_dir, device):
    model = load_model(checkpoint, device)
    dataset = load_dataset(data_dir)
    config = model.config
    if (tuple(dataset.resolution.overview), tuple(dataset.resolution.wrist)) != (config.overview_size,
                                                                                 config.wrist_size):
        raise DataError(f"{data_dir}: resolution overview {dataset.resolution.overview}, wrist "
                        f"{dataset.resolution.wrist}; the checkpoint was built for {config.overview_size}, "
                        f"{config.wrist_size}")
    return model, dataset


def _provenance(checkpoint, dataset) -> dict:
    metadata = read_metadata(checkpoint)
    return {"checkpoint": str(checkpoint), "checkpoint_data_digest": metadata.get("data_digest"),
            "data_digest": dataset.digest, "same_data": metadata.get("data_digest") == dataset.digest,
            "synthetic_data": bool(dataset.manifest.get("synthetic", False))}


def evaluate(checkpoint, data_dir, split: str = "val", *, device: str = "cpu", batch_size: int = 256) -> dict:
    model, dataset = _load(checkpoint, data_dir, device)
    rows = dataset.indices(split)
    if len(rows) == 0:
        raise DataError(f"{data_dir}: no rows in split {split!r} (counts: {dataset.manifest.get('counts')})")
    joined = _outputs(model, dataset, rows, device, batch_size)
    metrics = proposal_metrics(joined, dataset.take(rows, LABEL_FIELDS), dataset.arrays["port_present"][rows])
    return {"split": split, **metrics, **_provenance(checkpoint, dataset)}


def _families_of(dataset, rows) -> np.ndarray | None:
    plan = dataset.manifest.get("plan")
    if not plan:
        return None
    cells = [(f, d) for f in plan["families"] for d in plan["difficulties"]]
    return np.asarray([cells[k % len(cells)][0] for k in dataset.instance[rows] % INSTANCE_STRIDE])


def evaluate_splits(checkpoint, data_dir, splits=None, *, device: str = "cpu", batch_size: int = 256) -> dict:
    """Metrics of every held-out split with rows (or of `splits`), and per family where the plan is known."""
    model, dataset = _load(checkpoint, data_dir, device)
    result = {"splits": {}, **_provenance(checkpoint, dataset)}
    for split in splits or HELD_OUT:
        rows = dataset.indices(split)
        if len(rows) == 0:
            continue
        joined = _outputs(model, dataset, rows, device, batch_size)
        labels = dataset.take(rows, LABEL_FIELDS)
        present = dataset.arrays["port_present"][rows]
        entry = {"all": proposal_metrics(joined, labels, present)}
        families = _families_of(dataset, rows)
        if families is not None:
            for family in language.FAMILIES:
                mask = families == family
                if mask.any():
                    entry[family] = proposal_metrics({k: v[mask] for k, v in joined.items()},
                                                     {k: v[mask] for k, v in labels.items()}, present[mask])
        result["splits"][split] = entry
    if not result["splits"]:
        raise DataError(f"{data_dir}: no rows in any of {splits or HELD_OUT}")
    return result


# ------------------------------------------------------------------------------------------------ closed loop


def _pair_switch(sources) -> ProposalSource:
    """One source over `sources`, member `settings` (int32) per instance (each sees what it may)."""

    def init(obs, settings):
        index = jnp.int32(0) if settings is None else jnp.asarray(settings, jnp.int32)
        return index, tuple(source.init(for_source(source, obs), None) for source in sources)

    def propose(obs, key, state):
        index, states = state
        outs, states = zip(*(source.propose(for_source(source, obs), key, s) for source, s in zip(sources, states)))
        chosen = jax.tree.map(lambda *xs: jnp.stack(xs)[index], *(as_command(out) for out in outs))
        return chosen, (index, tuple(states))

    return ProposalSource("pair:" + ",".join(s.name for s in sources), init, propose,
                          privileged=any(s.privileged for s in sources))


def closed_loop(checkpoint=None, *, splits=("test",), instances: int = 4, seed: int = 7,
                families=language.FAMILIES, difficulties=DIFFICULTY_NAMES, chunk: int = 36,
                num_steps: int | None = None, progress: bool = True) -> dict:
    """The learned source against the oracle on `instances` held-out instances per family and difficulty of
    each of `splits` (see the module docstring); results keyed "split/family" ("split/all", and "all/all"
    over every split)."""
    if isinstance(splits, str) or not splits or any(s not in HELD_OUT for s in splits):
        raise ValueError(f"splits must be a non-empty sequence of {HELD_OUT}, got {splits!r}")
    checkpoint = Path(DEFAULT_CHECKPOINT if checkpoint is None else checkpoint)
    metadata = read_metadata(checkpoint)
    camera = checkpoint_camera(checkpoint)
    if camera.width != camera.height:
        raise ValueError(f"closed_loop needs square views, the checkpoint's are {camera.height} x {camera.width}")
    size, rate_hz = (camera.height, camera.width), camera.rate_hz
    embedding = metadata.get("embedding", "minilm")
    env, _ = camera_env(camera.width, rate_hz)
    sources = (oracle_source(), vla_source(checkpoint, env.config.shield))
    rollout = make_batch_rollout(env, _pair_switch(sources), num_steps=num_steps)
    plan = PlanSettings(instances=tuple((split, instances) for split in splits), seed=seed, families=tuple(families),
                        difficulties=tuple(difficulties), counterfactual_fraction=0.0, paired_fraction=0.0)
    plans = plan_rollouts(plan)
    embed = embedder(embedding)
    success = np.zeros((len(plans), 2), bool)
    failure = np.zeros((len(plans), 2), np.int32)
    started = time.perf_counter()
    bar = tqdm(total=len(plans), desc="closed loop", unit="instance", disable=not progress, file=sys.stderr)
    for start in range(0, len(plans), chunk):
        part = plans[start:start + chunk]
        batch = part + [part[-1]] * (chunk - len(part))
        params, keys = task_batch(batch, embed, seed)
        both = jax.tree.map(lambda x: jnp.concatenate([x, x]), (params, keys))
        index = jnp.concatenate([jnp.zeros(chunk, jnp.int32), jnp.ones(chunk, jnp.int32)])
        outcome, _ = rollout(*both, index)
        ok = np.asarray(outcome.success).reshape(2, chunk)[:, :len(part)].T
        success[start:start + len(part)] = ok
        failure[start:start + len(part)] = np.asarray(outcome.failure).reshape(2, chunk)[:, :len(part)].T
        bar.update(len(part))
    bar.close()
    family_of = np.asarray([p.family for p in plans])
    split_of = np.asarray([p.split for p in plans])
    groups = [(split, family) for split in splits for family in list(families) + ["all"]]
    if len(splits) > 1:
        groups.append(("all", "all"))
    rows = {}
    for split, family in groups:
        mask = ((split_of == split) | (split == "all")) & ((family_of == family) | (family == "all"))
        n = int(mask.sum())
        entry = {"instances": n}
        for column, name in enumerate(("oracle", "paco-vla")):
            k = int(success[mask, column].sum())
            low, high = wilson_interval(k, n)
            entry[name] = {"success": k / n if n else math.nan, "successes": k, "wilson95": [low, high],
                           "failures": {str(code): int(np.sum(failure[mask, column] == code))
                                        for code in np.unique(failure[mask, column]) if code}}
        b, c = paired_counts(success[mask, 0], success[mask, 1])
        entry["oracle_only"], entry["vla_only"], entry["mcnemar_p"] = b, c, mcnemar_exact(b, c)
        rows[f"{split}/{family}"] = entry
    return {"splits": list(splits), "instances_per_cell": instances, "seed": seed, "checkpoint": str(checkpoint),
            "camera": {"size": list(size), "rate_hz": rate_hz}, "embedding": embedding,
            "num_steps": num_steps or env.config.max_steps, "seconds": round(time.perf_counter() - started, 1),
            "platform": jax.default_backend(), "families": rows}


# ---------------------------------------------------------------------------------------------------- reports


def _cell(value) -> str:
    if isinstance(value, float):
        return "-" if math.isnan(value) else f"{value:.3f}"
    return str(value)


def markdown(result: dict) -> str:
    if "families" in result:  # closed loop
        lines = [f"Closed loop on held-out splits {', '.join(result['splits'])} ({result['instances_per_cell']} instances per "
                 f"family and difficulty, seed {result['seed']}, camera {result['camera']['size'][0]} px at "
                 f"{result['camera']['rate_hz']:g} Hz, {result['platform']}, {result['seconds']} s); task success "
                 "with Wilson 95% intervals, the same instances and keys for both.", "",
                 "| split | family | n | oracle | PaCo-VLA | oracle only / VLA only | McNemar p |",
                 "|---|---|---|---|---|---|---|"]
        for key, entry in result["families"].items():
            split, family = key.split("/")
            cells = [f"{entry[name]['success']:.3f} [{entry[name]['wilson95'][0]:.3f}, "
                     f"{entry[name]['wilson95'][1]:.3f}]" for name in ("oracle", "paco-vla")]
            lines.append(f"| {split} | {family} | {entry['instances']} | {cells[0]} | {cells[1]} | {entry['oracle_only']} / "
                         f"{entry['vla_only']} | {entry['mcnemar_p']:.3g} |")
        return "\n".join(lines) + "\n"
    lines = [f"Held-out rows of {result['data_digest'][:12]} (checkpoint {result['checkpoint']}; same data as its "
             f"training: {result['same_data']}).", "", "| split | part | " + " | ".join(REPORTED) + " |",
             "|" + "---|" * (len(REPORTED) + 2)]
    for split, entry in result["splits"].items():
        for part, metrics in entry.items():
            lines.append(f"| {split} | {part} | " + " | ".join(_cell(metrics[k]) for k in REPORTED) + " |")
    return "\n".join(lines) + "\n"


def _write(out_dir: Path, name: str, result: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{name}.json").write_text(json.dumps(result, indent=1, default=float) + "\n")
    (out_dir / f"{name}.md").write_text(markdown(result))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="paco eval proposal", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    parser.add_argument("--data", type=Path, default=None, help="a folder of shards (held-out rows)")
    parser.add_argument("--split", action="append", choices=SPLITS, default=None,
                        help="held-out split(s) (default: every held-out split with rows; closed loop: test)")
    parser.add_argument("--out", type=Path, default=None, help="write JSON and Markdown here")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--closed-loop", action="store_true", help="run the source against the oracle")
    parser.add_argument("--instances", type=int, default=4, help="closed loop: per family and difficulty")
    parser.add_argument("--seed", type=int, default=7, help="closed loop: the instances' seed")
    parser.add_argument("--chunk", type=int, default=36, help="closed loop: instances per compiled batch")
    parser.add_argument("--json", default=None, help="(held-out rows) also write the metrics to this file")
    args = parser.parse_args(argv)
    if args.closed_loop:
        result = closed_loop(args.checkpoint, splits=tuple(args.split or ["test"]), instances=args.instances,
                             seed=args.seed, chunk=args.chunk)
        name = "proposal_closed_loop"
    else:
        if args.data is None:
            parser.error("--data is needed (or --closed-loop)")
        result = evaluate_splits(args.checkpoint, args.data, args.split, device=args.device)
        name = "proposal_eval"
    print(markdown(result))
    if args.out:
        _write(args.out, name, result)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
