"""The EV charging-gun transfer task: its instances, difficulty and environment (the scene is
`envs.scene.EV_GUN_SCENE`, the task reference `paco_jax.constants.EV_GUN_REFERENCE`).

Owns `EV_DIFFICULTIES`, `sample_ev_task` / `sample_ev_tasks` (pure functions of a key, like
`envs.tasks.sample_task`: vmap for a batch), `ev_env_config` and `EV_TRIAL_TIME_S`. The shield, the
proposal interface and the sources are the connector task's: only the scene, its part
(`envs.scene.EV_INLET`: the oracle's INSERT regime for it is "plug") and the reference change.

An instance: the shroud's clearance across y (0.3-0.6 mm) and its 150 um press fit across x, its lead-in
chamfer (1.5-2.5 mm), a 20 mm deep shroud, the start pose and the believed inlet position perturbed by
difficulty. Depth counts from the shroud's mouth to the pins' tips; inserted is the pins 8 mm into their holes
(28 mm, `EV_GUN_REFERENCE.insertion_depth_m`: each instance's `insertion_depth` is that minus its chamfer,
because `InsertionEnv.success_depth` adds the chamfer). The difficulties are ours, scaled to the gun: its
capture range (chamfer + half the clearance, 1.65-2.8 mm) is about three times the connector's, and hard
belief errors (up to 3 mm) reach past it, as the connector's hard ones pass its own.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.insertion import EnvConfig
from envs.scene import EV_GUN_SCENE, EV_INLET, EV_MATERIAL, SceneConfig
from envs.tasks import DIFFICULTY_NAMES, Difficulty, TaskParams, sample_task
from paco_jax.constants import EV_GUN_REFERENCE

EV_DIFFICULTIES = {
    "easy": Difficulty("easy", 0.0010, 0.002, 0.005, 0.0005),
    "medium": Difficulty("medium", 0.0020, 0.003, 0.010, 0.0015),
    "hard": Difficulty("hard", 0.0030, 0.004, 0.020, 0.0030),
}
EV_HOLE_DEPTH_M = 0.020
EV_CLEARANCE_M = (0.0003, 0.0006)
EV_CHAMFER_M = (0.0015, 0.0025)
EV_TRIAL_TIME_S = 4.0  # the twin's trials run up to 4 s too (paco robot run --max-time)


def ev_env_config(**changes) -> EnvConfig:
    """The EV task's environment: its scene and reference, the shield and the rest as the connector's."""
    return EnvConfig(**{"scene": EV_GUN_SCENE, "reference": EV_GUN_REFERENCE, "max_time_s": EV_TRIAL_TIME_S,
                        **changes})


def sample_ev_task(key, difficulty: str = "easy", scene: SceneConfig = EV_GUN_SCENE, dtype=jnp.float32) -> TaskParams:
    """One EV instance (module docstring); vmap over keys for a batch."""
    if difficulty not in EV_DIFFICULTIES:
        raise ValueError(f"difficulty must be one of {sorted(EV_DIFFICULTIES)}, got {difficulty!r}")
    if not scene.pins or scene.num_ports != 1:
        raise ValueError("scene must be a one-port scene with pins (envs.scene.EV_GUN_SCENE)")
    level = EV_DIFFICULTIES[difficulty]
    base = sample_task(key, scene, "easy", clearance_m=EV_CLEARANCE_M, chamfer_m=EV_CHAMFER_M, dtype=dtype)
    keys = jax.random.split(jax.random.fold_in(key, 17), 4)
    u = lambda k, shape, lo, hi: jax.random.uniform(k, shape, dtype, lo, hi)  # noqa: E731
    start = jnp.concatenate([u(keys[0], (2,), -level.lateral_m, level.lateral_m),
                             u(keys[1], (1,), -level.height_m, level.height_m),
                             u(keys[2], (3,), -level.angle_rad, level.angle_rad)])
    belief = jnp.concatenate([u(keys[3], (1, 2), -level.belief_m, level.belief_m), jnp.zeros((1, 1), dtype)], axis=1)
    nose = scene.peg_half_width_m
    half_y = base.hole_half[:, 1]
    hole_half = jnp.stack([jnp.full_like(half_y, nose - EV_INLET.interference_m), half_y], axis=1)
    return base._replace(hole_half=hole_half, hole_depth=jnp.full((1,), EV_HOLE_DEPTH_M, dtype),
                         material=jnp.int32(EV_MATERIAL), start_offset=start, belief_error=belief,
                         home=base.port_pos[0] + belief[0],
                         insertion_depth=(EV_GUN_REFERENCE.insertion_depth_m - base.chamfer[0]).astype(dtype),
                         difficulty=jnp.int32(DIFFICULTY_NAMES.index(difficulty)))


def sample_ev_tasks(key, count: int, difficulty: str = "easy", **options) -> TaskParams:
    """A batch of `count` EV instances from `count` independent keys."""
    if not (isinstance(count, int) and count >= 1):
        raise ValueError(f"count must be an integer >= 1, got {count!r}")
    return jax.vmap(lambda k: sample_ev_task(k, difficulty, **options))(jax.random.split(key, count))
