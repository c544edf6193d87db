"""The insertion scene's physics step with its contact work cut to the collider boxes that can touch.

Owns `step` and `forward` (what `envs.insertion` runs in place of `mjx.step` / `mjx.forward`),
`separation` (a conservative gap between two boxes) and `unchecked_boxes`.

MJX collides every geom pair the contact bits allow, all of them every step (no dynamic culling): in this
scene the connector against the collider's 13 boxes, 4 contact points each, so 52 contacts and 208 pyramidal
rows through constraint assembly and the Newton solve, whether any of them touches or not. With
`SceneConfig.collide_pairs = k` (> 0) the step instead:

1. measures, for each collider box, the separating-axis gap to the connector along the 6 face normals of
   the two boxes (`separation`: > 0 proves the boxes apart; the 9 edge-edge axes are left out, so it can only
   under-estimate the gap, never call touching boxes apart);
2. runs MJX's own box-box narrow phase (`collision_convex.box_box`, the same function and contact parameters
   as `mjx.step`) on the k boxes with the smallest gap;
3. assembles and solves the 4 k contacts' constraints (MJX's `make_constraint` and `solve`), the model having
   been compiled with `max_contact_points = 4 k`, which sizes MJX's contact and constraint arrays to that.

Whenever at most k boxes have a gap <= 0, every box left out is provably apart from the connector, so its
contacts would all have been inactive (MJX zeroes their rows): the step computes the same contact forces as
`mjx.step` over every pair, only without the zero rows (the rows' order differs, so sums round differently).
`unchecked_boxes` counts the boxes beyond k that could touch; the environment accumulates the substeps where
it is non-zero (`Outcome.contact_overflow`), so a run says whether it ever left a touching box out.
Everything else is MJX's pipeline in `mjx.forward`'s order (mujoco-mjx 3.17.0, `_src/forward.py`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, sensor, smooth, solver
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src.collision_convex import box_box
from mujoco.mjx._src.types import GeomType, IntegratorType

CONTACTS_PER_BOX = box_box.ncon  # MJX's box-box emits 4 contact points per pair


def separation(pos1, mat1, size1, pos2, mat2, size2):
    """A lower bound on the distance between two boxes (world centre, rotation with the box axes as columns,
    half sizes): the largest gap along the 6 face normals. > 0: the boxes are apart; <= 0: they may touch."""
    axes = jnp.concatenate([mat1.T, mat2.T])  # (6, 3) unit face normals
    radius1 = jnp.abs(axes @ mat1) @ size1
    radius2 = jnp.abs(axes @ mat2) @ size2
    return jnp.max(jnp.abs(axes @ (pos2 - pos1)) - radius1 - radius2)


def _gaps(m, d, peg_geom: int, boxes):
    """(B,) `separation` of the connector from each collider box."""
    boxes = jnp.asarray(boxes)
    return jax.vmap(separation, in_axes=(None, None, None, 0, 0, 0))(
        d.geom_xpos[peg_geom], d.geom_xmat[peg_geom], m.geom_size[peg_geom], d.geom_xpos[boxes],
        d.geom_xmat[boxes], m.geom_size[boxes])


def unchecked_boxes(m, d, peg_geom: int, boxes, collide_pairs: int):
    """How many collider boxes beyond the `collide_pairs` nearest could touch the connector (0: none left out
    can), from the geom poses in `d` (those the step's collision used)."""
    return jnp.maximum(jnp.sum(_gaps(m, d, peg_geom, boxes) <= 0) - collide_pairs, 0)


def _collision(m, d, peg_geom: int, collide_pairs: int):
    groups = collision_driver._contact_groups(m, d)
    if len(groups) != 1:
        raise ValueError(f"collide_pairs needs one box-box contact group (the connector and the collider's boxes), "
                         f"got {len(groups)}")
    (key, contact), = groups.items()
    if tuple(int(t) for t in key.types) != (int(GeomType.BOX), int(GeomType.BOX)):
        raise ValueError(f"collide_pairs needs box-box pairs, got geom types {key.types}")
    dim, efc_address = d._impl.contact.dim, d._impl.contact.efc_address
    if dim.shape[0] != CONTACTS_PER_BOX * collide_pairs:
        raise ValueError(f"the model has room for {dim.shape[0]} contacts, collide_pairs = {collide_pairs} needs "
                         f"{CONTACTS_PER_BOX * collide_pairs} (compile it with max_contact_points = 4 x collide_pairs)")
    pairs = contact.geom
    other = jnp.where(pairs[:, 0] == peg_geom, pairs[:, 1], pairs[:, 0])
    gaps = jax.vmap(separation, in_axes=(None, None, None, 0, 0, 0))(
        d.geom_xpos[peg_geom], d.geom_xmat[peg_geom], m.geom_size[peg_geom], d.geom_xpos[other],
        d.geom_xmat[other], m.geom_size[other])
    _, nearest = jax.lax.top_k(-gaps, collide_pairs)
    fields = dict(includemargin=contact.includemargin, friction=contact.friction, solref=contact.solref,
                  solreffriction=contact.solreffriction, solimp=contact.solimp, geom1=contact.geom1,
                  geom2=contact.geom2, geom=contact.geom)
    fields = {name: jnp.repeat(value[nearest], CONTACTS_PER_BOX, axis=0) for name, value in fields.items()}
    dist, pos, frame = box_box(m, d, key, contact.geom[nearest])
    contact = contact.replace(dist=dist, pos=pos, frame=frame, dim=dim, efc_address=efc_address, **fields)
    return d.tree_replace({"_impl.contact": contact})


def _position(m, d, peg_geom: int, collide_pairs: int):
    """`mjx`'s fwd_position with the culled collision."""
    for fn in (smooth.kinematics, smooth.com_pos, smooth.camlight, smooth.tendon, smooth.crb,
               smooth.tendon_armature, smooth.factor_m):
        d = fn(m, d)
    d = _collision(m, d, peg_geom, collide_pairs)
    d = constraint.make_constraint(m, d)
    return smooth.transmission(m, d)


def forward(m, d, peg_geom: int, collide_pairs: int):
    """`mjx.forward` (collide_pairs 0) or its culled form."""
    if collide_pairs == 0:
        return mjx.forward(m, d)
    d = _position(m, d, peg_geom, collide_pairs)
    d = sensor.sensor_pos(m, d)
    d = mjx_forward.fwd_velocity(m, d)
    d = sensor.sensor_vel(m, d)
    d = mjx_forward.fwd_actuation(m, d)
    d = mjx_forward.fwd_acceleration(m, d)
    d = solver.solve(m, d)
    return sensor.sensor_acc(m, d)


def step(m, d, peg_geom: int, collide_pairs: int):
    """`mjx.step` (collide_pairs 0) or its culled form (the scene's integrator, implicitfast)."""
    if collide_pairs == 0:
        return mjx.step(m, d)
    if m.opt.integrator != IntegratorType.IMPLICITFAST:
        raise ValueError(f"collide_pairs needs the implicitfast integrator, got {m.opt.integrator}")
    return mjx_forward.implicit(m, forward(m, d, peg_geom, collide_pairs))
