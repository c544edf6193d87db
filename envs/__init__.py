"""envs: the MJX connector-insertion environment that every simulated table runs on.

`scene` generates the MJCF, `model` batches per-instance geometry and material, `insertion` is the pure
reset/step/rollout API under the shield, `tasks` samples initial states, `nominal` is the scripted proposal
source, `sharding` spreads the batch over devices and `recording` writes rerun files.
"""
