"""The learned vision-language proposal model of PaCo-VLA: it proposes what the shield governs.

From what a robot senses (two RGB-D views, the instruction's words and its frozen sentence vector, the
wrench, the tip pose, the committed stage and binding, the workcell's nominal layout) it proposes the binding
(which port slot), the task stage, a recovery cue, the compliance regime (which selects the schedule
theta_hat), a target correction where the camera shows the port moved, and validity (it abstains where scene
and instruction disagree). Modules, lightest first:

* `config`: sizes, input scales, loss weights and the training recipe per preset (tiny, cpu, gpu);
* `data`: the shard contract (exact array names, dtypes, shapes), validation, manifest, batches (numpy);
* `geometry`: the pinhole projection of believed ports to slot pixels (numpy or JAX);
* `synthetic`: SYNTHETIC shards for tests (a learnable stand-in task, not the simulator);
* `rows`: the data plan (held-out splits by instance seed, paraphrase and colour/shape combination, paired
  counterfactuals), the data-collection source (oracle, perturbed oracle, nonsemantic) and the rows of a
  rollout's camera ticks with their labels; `generate`: `paco data proposal`, the shards from the engine;
* `metrics`: the scores of validation, evaluation and tests;
* `checkpoint`: safetensors checkpoints with their provenance, loadable without torch;
* `model` (torch): the network and its loss; `train` (`paco train proposal`) and `evaluate` (`paco eval
  proposal`, held-out rows and the closed loop against the oracle): the command lines;
* `jax_model`: the same forward pass in JAX, `params_from_torch`;
* `source`: the model as a non-privileged `ProposalSource` at the policy rate (registered as "paco-vla").

This package file imports nothing, so `proposals.vla.source` and `proposals.vla.data` load without torch.
"""
