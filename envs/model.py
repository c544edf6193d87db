"""Per-instance MJX models: one compiled scene, with each instance's geometry and material written in.

Owns `SceneIndex` (where the peg, the ports' boxes, the collider's boxes and the sensors sit in the compiled
model) and `instance_model`, a pure function `(base model, task params, active port) -> mjx.Model` that
`vmap` batches: the fields it replaces (geom size, pos, quat, rgba, friction, solref, solimp) get a batch
axis, everything else stays shared, as MuJoCo Playground's domain randomisation does with `in_axes`. The
visual port slots get each port's geometry and colour (an absent slot is transparent); the collider gets the
geometry of the `active` port (the one nearest the connector), the connector and the collider the material's
contact. Calling it inside the vmapped rollout keeps that bookkeeping implicit and the batch's memory small.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np

from envs.scene import MATERIALS, SceneConfig
from envs.tasks import TaskParams


@dataclasses.dataclass(frozen=True)
class SceneIndex:
    """Static indices into the compiled model."""

    peg_geom: int
    port_geom_start: int  # port p's (visual) boxes are [start + p * G, start + (p + 1) * G)
    collider_geom_start: int  # the collider's boxes are [start, start + G)
    geoms_per_port: int
    num_ports: int
    force_adr: int  # sensordata slice of the wrist force (3)
    torque_adr: int  # and of the wrist torque (3)
    wrist_site: int
    tip_site: int
    connector_body: int
    pin_geoms: tuple = ()  # the connector's pins (an EV gun's), which take the part's contact as the peg does

    @classmethod
    def of(cls, model: mujoco.MjModel, scene: SceneConfig) -> "SceneIndex":
        name = lambda kind, n: mujoco.mj_name2id(model, kind, n)  # noqa: E731
        start = name(mujoco.mjtObj.mjOBJ_GEOM, "port0_g0")
        for p in range(scene.num_ports):
            for g in range(scene.geoms_per_port):
                if name(mujoco.mjtObj.mjOBJ_GEOM, f"port{p}_g{g}") != start + p * scene.geoms_per_port + g:
                    raise ValueError("port geoms are not contiguous in the compiled model")
        sensor = lambda n: int(model.sensor_adr[name(mujoco.mjtObj.mjOBJ_SENSOR, n)])  # noqa: E731
        collider = name(mujoco.mjtObj.mjOBJ_GEOM, "collider_g0")
        for g in range(scene.geoms_per_port):
            if name(mujoco.mjtObj.mjOBJ_GEOM, f"collider_g{g}") != collider + g:
                raise ValueError("collider geoms are not contiguous in the compiled model")
        return cls(peg_geom=name(mujoco.mjtObj.mjOBJ_GEOM, "peg"), port_geom_start=start, collider_geom_start=collider,
                   geoms_per_port=scene.geoms_per_port, num_ports=scene.num_ports,
                   force_adr=sensor("wrist_force"), torque_adr=sensor("wrist_torque"),
                   wrist_site=name(mujoco.mjtObj.mjOBJ_SITE, "wrist"), tip_site=name(mujoco.mjtObj.mjOBJ_SITE, "tip"),
                   connector_body=name(mujoco.mjtObj.mjOBJ_BODY, "connector"),
                   pin_geoms=tuple(name(mujoco.mjtObj.mjOBJ_GEOM, f"pin{k}") for k in range(len(scene.pins))))


def material_table(dtype=jnp.float32):
    """(friction (K,3), solref (K,2), solimp (K,5), rgba (K,4)) for the K materials, in `MATERIALS` order."""
    friction = np.array([[m.friction, 0.005, 0.0001] for m in MATERIALS])
    solref = np.array([[m.solref_timeconst_s, 1.0] for m in MATERIALS])
    solimp = np.array([[m.solimp_dmin, 0.99, m.solimp_width_m, 0.5, 2.0] for m in MATERIALS])
    rgba = np.array([m.rgba for m in MATERIALS])
    return tuple(jnp.asarray(table, dtype) for table in (friction, solref, solimp, rgba))


def instance_model(base, scene: SceneConfig, index: SceneIndex, params: TaskParams, active=None):
    """The base MJX model with this instance's ports, material and the collider on port `active` (default
    the target). Pure; vmap over `params` for a batch."""
    dtype = base.geom_size.dtype
    active = params.target_port if active is None else active

    def one_port(hole_half, depth, chamfer):
        return scene.port_boxes(hole_half[0], hole_half[1], depth, chamfer, xp=jnp)

    ports = [one_port(params.hole_half[p], params.hole_depth[p], params.chamfer[p]) for p in range(index.num_ports)]
    G = index.geoms_per_port
    start, stop = index.port_geom_start, index.port_geom_start + index.num_ports * G
    cat = lambda field: jnp.concatenate([getattr(b, field) for b in ports]).astype(dtype)  # noqa: E731
    # An absent slot is transparent (the cameras skip it) and never collides (only the collider does).
    rgba = jnp.asarray(params.port_rgba).at[:, 3].multiply(jnp.asarray(params.port_present)).astype(dtype)
    rgba = jnp.repeat(rgba, G, axis=0)
    collider = one_port(params.hole_half[active], params.hole_depth[active], params.chamfer[active])
    c0 = index.collider_geom_start
    friction, solref, solimp, colours = (t.astype(dtype)[params.material] for t in material_table(dtype))
    collide = jnp.asarray([index.peg_geom, *index.pin_geoms, *range(c0, c0 + G)])
    model = base.replace(
        geom_size=base.geom_size.at[start:stop].set(cat("size")).at[c0:c0 + G].set(collider.size.astype(dtype)),
        geom_pos=base.geom_pos.at[start:stop].set(cat("pos")).at[c0:c0 + G].set(collider.pos.astype(dtype)),
        geom_quat=base.geom_quat.at[start:stop].set(cat("quat")).at[c0:c0 + G].set(collider.quat.astype(dtype)),
        geom_rgba=base.geom_rgba.at[start:stop].set(rgba).at[index.peg_geom].set(colours),
        geom_friction=base.geom_friction.at[collide].set(friction),
        geom_solref=base.geom_solref.at[collide].set(solref),
        geom_solimp=base.geom_solimp.at[collide].set(solimp),
    )
    return model
