"""Per-instance MJX models: one compiled scene, with each instance's geometry and material written in.

Owns `SceneIndex` (where the peg, the ports' boxes and the sensors sit in the compiled model) and
`instance_model`, a pure function `(base model, task params) -> mjx.Model` that `vmap` batches: the
fields it replaces (geom size, pos, quat, rgba, friction, solref, solimp) get a batch axis, everything
else stays shared, as MuJoCo Playground's domain randomisation does with `in_axes`. Calling it inside the
vmapped rollout keeps that bookkeeping implicit and the batch's memory small.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np

from envs.scene import MATERIALS, SceneConfig, port_geometry
from envs.tasks import TaskParams


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Static indices into the compiled model."""

    peg_geom: int
    port_geom_start: int  # port p's boxes are [start + p * G, start + (p + 1) * G)
    geoms_per_port: int
    num_ports: int
    force_adr: int  # sensordata slice of the wrist force (3)
    torque_adr: int  # and of the wrist torque (3)
    wrist_site: int
    tip_site: int
    connector_body: int

    @classmethod
    def of(cls, model: mujoco.MjModel, scene: SceneConfig) -> "SceneIndex":
        name = lambda kind, n: mujoco.mj_name2id(model, kind, n)  # noqa: E731
        start = name(mujoco.mjtObj.mjOBJ_GEOM, "port0_g0")
        for p in range(scene.num_ports):
            for g in range(scene.geoms_per_port):
                if name(mujoco.mjtObj.mjOBJ_GEOM, f"port{p}_g{g}") != start + p * scene.geoms_per_port + g:
                    raise ValueError("port geoms are not contiguous in the compiled model")
        sensor = lambda n: int(model.sensor_adr[name(mujoco.mjtObj.mjOBJ_SENSOR, n)])  # noqa: E731
        return cls(peg_geom=name(mujoco.mjtObj.mjOBJ_GEOM, "peg"), port_geom_start=start,
                   geoms_per_port=scene.geoms_per_port, num_ports=scene.num_ports,
                   force_adr=sensor("wrist_force"), torque_adr=sensor("wrist_torque"),
                   wrist_site=name(mujoco.mjtObj.mjOBJ_SITE, "wrist"), tip_site=name(mujoco.mjtObj.mjOBJ_SITE, "tip"),
                   connector_body=name(mujoco.mjtObj.mjOBJ_BODY, "connector"))


def material_table(dtype=jnp.float32):
    """(friction (K,3), solref (K,2), solimp (K,5)) for the K materials, in `MATERIALS` order."""
    friction = np.array([[m.friction, 0.005, 0.0001] for m in MATERIALS])
    solref = np.array([[m.solref_timeconst_s, 1.0] for m in MATERIALS])
    solimp = np.array([[m.solimp_dmin, 0.99, m.solimp_width_m, 0.5, 2.0] for m in MATERIALS])
    return jnp.asarray(friction, dtype), jnp.asarray(solref, dtype), jnp.asarray(solimp, dtype)


def instance_model(base, scene: SceneConfig, index: SceneIndex, params: TaskParams):
    """The base MJX model with this instance's ports and material. Pure; vmap over `params` for a batch."""
    dtype = base.geom_size.dtype

    def one_port(hole_half, depth, chamfer):
        return port_geometry(hole_half[0], hole_half[1], depth, chamfer, block_half=scene.block_half_width_m,
                             floor_thickness=scene.floor_thickness_m, chamfered=scene.chamfered, xp=jnp)

    ports = [one_port(params.hole_half[p], params.hole_depth[p], params.chamfer[p]) for p in range(index.num_ports)]
    start, stop = index.port_geom_start, index.port_geom_start + index.num_ports * index.geoms_per_port
    cat = lambda field: jnp.concatenate([getattr(b, field) for b in ports]).astype(dtype)  # noqa: E731
    rgba = jnp.repeat(params.port_rgba.astype(dtype), index.geoms_per_port, axis=0)
    friction, solref, solimp = (t.astype(dtype)[params.material] for t in material_table(dtype))
    collide = jnp.asarray([index.peg_geom, *range(start, stop)])
    return base.replace(
        geom_size=base.geom_size.at[start:stop].set(cat("size")),
        geom_pos=base.geom_pos.at[start:stop].set(cat("pos")),
        geom_quat=base.geom_quat.at[start:stop].set(cat("quat")),
        geom_rgba=base.geom_rgba.at[start:stop].set(rgba),
        geom_friction=base.geom_friction.at[collide].set(friction),
        geom_solref=base.geom_solref.at[collide].set(solref),
        geom_solimp=base.geom_solimp.at[collide].set(solimp),
    )
