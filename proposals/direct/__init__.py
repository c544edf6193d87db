"""Direct learned-action baselines of Table 3: small from-scratch re-implementations of OpenVLA's action-token
interface, Diffusion Policy, ACT and Octo (PyTorch), trained on the engine's demonstrations and executed for
a batch of environments at once.

Modules: `data` (the demonstration format, shards, training windows), `synthetic` (a stand-in task for tests),
`common` and `diffusion` (shared pieces), `base` (the policy interface, training settings, registry), one
module per policy (`openvla_tokens`, `diffusion_policy`, `act`, `octo`), `checkpoint`, `training`
(`train(...)`), `runner` (`make_runner(...)`), `cli` (`paco train dp|act|octo|openvla ...`).

This package imports torch and nothing from the simulator; the environment passes observations to the runner
(torch tensors, or JAX arrays through DLPack) and receives task-space delta poses.
"""

from proposals.direct.base import POLICY_NAMES, PRESET_NAMES

__all__ = ["POLICY_NAMES", "PRESET_NAMES"]
