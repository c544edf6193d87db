"""The robot loop and the simulator run the same task reference: their shared settings agree.

`hardware.loop.LoopSettings` repeats `envs.insertion.EnvConfig`'s stage-goal and speed defaults because the
robot side may not import JAX; this test keeps the two from drifting apart.
"""

from __future__ import annotations

from envs.insertion import EnvConfig
from envs.tasks import INSERTION_DEPTH_M
from hardware.loop import LoopSettings

SHARED = ("hover_height_m", "mouth_gap_m", "push_depth_m", "approach_speed", "align_speed", "insert_speed",
          "retreat_speed", "angular_speed", "goal_tolerance_m", "lateral_tolerance_m")


def test_loop_and_environment_share_their_task_reference_defaults():
    loop, env = LoopSettings(), EnvConfig()
    assert {name: getattr(loop, name) for name in SHARED} == {name: getattr(env, name) for name in SHARED}
    assert loop.insertion_depth_m == INSERTION_DEPTH_M
    assert loop.shield == env.shield
