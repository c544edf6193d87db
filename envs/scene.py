"""The connector-insertion scene: MJCF generated from a config, and the per-instance geometry that MJX batches.

Owns `SceneConfig` (static: what the compiled model contains), `MATERIALS` (friction, contact softness,
colour and the part's own force limit), `port_geometry` (the boxes of one port, written once for numpy and
jax.numpy so the MJCF and the batched per-instance model are the same geometry) and `build_mjcf` /
`compile_scene`.

The scene, in metres, z up, the insertion direction -z:

* A **carrier** body on six joints (slide x, y, z, hinge x, y, z) whose origin is the connector tip (the
  TCP), driven by stiff position actuators: the industrial arm in servo mode, reduced to its task space.
  Its own weight is compensated (`gravcomp`), as an arm's controller does.
* The **connector**, welded to the carrier: a box peg with a wrist site at its top face, where a MuJoCo
  force and torque sensor read what a flange-mounted F/T sensor reads (the connector's weight and every
  contact force on it).
* **Ports**: `num_ports` slots, each a mocap body (so a fixture can move mid-trial) holding a rectangular
  hole in a block of boxes: four walls, a floor, and with `chamfered` a 45-degree bevel on each rim (a lowered
  wall, an upper wall set back by the chamfer, and a tilted box whose face is the bevel). These are what the
  cameras see; they do not collide.
* **The collider**: one more port of collision boxes (invisible), a mocap body that the environment puts,
  with that port's geometry, on the port nearest the connector (`envs.insertion`). Ports stand at least two
  block widths apart, so the connector can touch at most one of them, and it changes ports only where it is
  far from both: the physics is that of every port colliding, at the cost of one (52 box-box contact slots,
  not 52 per port). MJX collides box-box well; it has no cylinder-box pair, so every collision geom is a box.

Two cameras (`camera_mounts`): `overview`, fixed in the world in front of the port line, framing every
port with a margin for fixture shifts; `wrist`, on the carrier, looking past the connector at the mouth
below its tip. `envs.camera` renders both in JAX; C MuJoCo's renderer shows the same views.

Per instance (batched by `envs.model.instance_model`): hole half-widths (clearance, shape, and the part's
fit), hole depth, chamfer size, port positions, colours, which slots hold a port, and the connector's
material (its contact, its fit, its colour and finish). Only the counts (`num_ports`, `chamfered`) change
the compiled model.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np


@dataclasses.dataclass(frozen=True)
class Material:
    """The connector's material: its contact with the socket, its fit in it, how it looks, what it tolerates."""

    name: str
    friction: float  # sliding friction coefficient
    solref_timeconst_s: float  # contact softness: MuJoCo solref time constant (>= 2 timesteps)
    solimp_dmin: float  # impedance at zero penetration (MuJoCo solimp[0]); lower is softer at first touch
    solimp_width_m: float  # penetration over which the impedance ramps up to 0.99
    rgba: tuple  # the connector's colour
    specular: float  # its finish for the cameras: 0 matte to 1 polished
    force_limit_n: float  # the part's admissible contact force |F| (N): above it the part is damaged
    interference_m: float  # its fit: the socket is this much narrower than the connector across x (a press fit)


# Contact softness is chosen so that working loads (a few N to tens of N) rest well above a micrometre of
# penetration: MJX's box-box clipping drops contact points shallower than 1e-6 m (absolute thresholds in
# mjx/_src/collision_convex.py), so a stiffer contact that C MuJoCo holds at 0.1 um chatters in MJX. The
# price is soft surfaces: measured on the twin, a press on the port floor yields 0.02 mm at 48 N (rubber),
# 0.19 mm at 31 N (metal) and 0.33 mm at 17 N (plastic); a missed-hole press on the rim top ~0.15-0.18 mm. The
# press fit (`interference_m`) is held by that softness: the walls yield elastically, the squeeze is their
# normal force and friction on it is what an insertion must push through. The three are calibrated so that
# each needs its own compliance (README, "Material-conditioned compliance"): rubber tolerates little force
# and needs a soft lateral schedule on the chamfer; metal is a tight fit that needs a stiff axial push;
# plastic lies between. Order: the language's (`envs.language.MATERIALS`: rubber, plastic, metal).
MATERIALS = (
    Material("soft_rubber", 0.80, 0.010, 0.95, 0.0020, (0.20, 0.20, 0.22, 1.0), 0.05, 3.5, 0.0),
    Material("rigid_plastic", 0.30, 0.020, 0.30, 0.0020, (0.85, 0.85, 0.80, 1.0), 0.25, 6.5, 0.00005),
    Material("metal", 0.30, 0.020, 0.50, 0.0020, (0.60, 0.62, 0.66, 1.0), 0.90, 40.0, 0.00008),
)
MATERIAL_NAMES = tuple(m.name for m in MATERIALS)

HOME_TIP_HEIGHT_M = 0.03  # the carrier's origin (connector tip) at zero joint position, above the port tops

PORT_COLOURS = ((0.85, 0.20, 0.15, 1.0), (0.15, 0.45, 0.85, 1.0), (0.20, 0.70, 0.25, 1.0),
                (0.95, 0.75, 0.10, 1.0), (0.55, 0.25, 0.70, 1.0), (0.95, 0.50, 0.10, 1.0))


@dataclasses.dataclass(frozen=True)
class SceneConfig:
    """What the compiled model contains. Hashable: it is a static argument of the jitted env functions."""

    num_ports: int = 1
    chamfered: bool = True
    peg_half_width_m: float = 0.004  # an 8 mm square connector
    peg_length_m: float = 0.020  # tip to wrist flange
    connector_mass_kg: float = 0.05
    block_half_width_m: float = 0.012  # outer half width of one port's block
    floor_thickness_m: float = 0.004
    max_hole_depth_m: float = 0.012  # the per-instance depth must stay within this
    port_spacing_m: float = 0.040  # default layout: ports on a line, this far apart
    timestep_s: float = 0.001  # physics step; 4 substeps per 250 Hz control sample
    servo_stiffness: tuple = (1.0e5, 1.0e5, 1.0e5, 300.0, 300.0, 300.0)  # N/m, N m/rad
    carrier_mass_kg: float = 0.5
    carrier_armature: tuple = (1.0, 1.0, 1.0, 0.002, 0.002, 0.002)  # reflected inertia of the arm
    solver_iterations: int = 4
    line_search_iterations: int = 6
    max_contact_points: int = -1  # MJX: keep only the deepest N contacts (-1: all)

    def __post_init__(self):
        def fail(field, limit, value):
            raise ValueError(f"SceneConfig.{field} must be {limit}, got {value!r}")

        if not (isinstance(self.num_ports, int) and 1 <= self.num_ports <= len(PORT_COLOURS)):
            fail("num_ports", f"an integer in [1, {len(PORT_COLOURS)}]", self.num_ports)
        for name in ("peg_half_width_m", "peg_length_m", "connector_mass_kg", "block_half_width_m",
                     "floor_thickness_m", "max_hole_depth_m", "port_spacing_m", "timestep_s", "carrier_mass_kg"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                fail(name, "a finite number > 0", value)
        if self.block_half_width_m <= 1.5 * self.peg_half_width_m:
            fail("block_half_width_m", f"> 1.5 x peg_half_width_m = {1.5 * self.peg_half_width_m}",
                 self.block_half_width_m)
        if self.port_spacing_m < 2 * self.block_half_width_m:
            fail("port_spacing_m", f">= 2 x block_half_width_m = {2 * self.block_half_width_m}", self.port_spacing_m)
        for name in ("servo_stiffness", "carrier_armature"):
            value = getattr(self, name)
            if len(value) != 6 or not all(math.isfinite(v) and v > 0 for v in value):
                fail(name, "6 finite numbers > 0", value)
        for name in ("solver_iterations", "line_search_iterations"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                fail(name, "an integer >= 1", getattr(self, name))
        if not (isinstance(self.max_contact_points, int) and (self.max_contact_points == -1
                                                              or self.max_contact_points >= 1)):
            fail("max_contact_points", "-1 or an integer >= 1", self.max_contact_points)

    @property
    def geoms_per_port(self) -> int:
        return 13 if self.chamfered else 5

    @property
    def collider_mocap(self) -> int:
        """The collider's mocap index: after the `num_ports` port slots."""
        return self.num_ports

    def default_port_positions(self) -> np.ndarray:
        """(num_ports, 3): ports on a line along x, centred on the origin, top faces at z = 0."""
        offsets = (np.arange(self.num_ports) - (self.num_ports - 1) / 2) * self.port_spacing_m
        return np.stack([offsets, np.zeros(self.num_ports), np.zeros(self.num_ports)], axis=1)


class CameraMount(NamedTuple):
    """A `<camera>` of the scene: MuJoCo's convention, looking along its own -z with +y up."""

    name: str
    body: str  # "world", or the body it rides on
    pos: tuple  # (3,) m, in that body's frame
    xyaxes: tuple  # (6,) its right (+x) and up (+y) axes in that body's frame
    fovy_deg: float  # vertical field of view


# The overview camera stands in front of the port line (-y) and looks down at it at this elevation, just
# far enough back that every port's block, shifted by up to the margin in x and y, lies inside a square
# image (a wider image sees more on the sides).
OVERVIEW_ELEVATION_DEG = 60.0
OVERVIEW_FOVY_DEG = 40.0
OVERVIEW_MARGIN_M = 0.010
# The wrist camera: on a bracket 25 mm to the -x and -y of the connector and 40 mm above its tip, aimed
# just in front of and 2 mm below the tip, where the mouth lies between hovering (4 mm above it) and full
# depth (4.5 mm below it). Seen diagonally, a fixture shift along x or along y moves the port's near corner
# and rims by the same number of pixels, beside the connector's two lit faces; the field spans about 21 mm
# at the mouth (the block is 24 mm wide), so 2 mm is about 5 pixels at 64 x 64 (measured in the tests).
WRIST_CAMERA_POS_M = (-0.025, -0.025, 0.040)
WRIST_CAMERA_TARGET_M = (-0.002, -0.002, -0.002)
WRIST_FOVY_DEG = 22.0


def _look_at_xyaxes(position, target, up) -> tuple:
    """MuJoCo `xyaxes` of a camera at `position` looking at `target`, with `up` as near its +y as it goes."""
    forward = np.asarray(target, float) - np.asarray(position, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, float))
    right /= np.linalg.norm(right)
    return tuple(np.concatenate([right, np.cross(right, forward)]).tolist())


def camera_mounts(config: "SceneConfig") -> tuple:
    """(overview, wrist) `CameraMount`s for this scene. The overview's distance follows the port layout."""
    elevation = math.radians(OVERVIEW_ELEVATION_DEG)
    tan_half = math.tan(math.radians(OVERVIEW_FOVY_DEG) / 2)
    back = np.array([0.0, -math.cos(elevation), math.sin(elevation)])  # from the aim point (origin) to the camera
    up = np.array([0.0, math.sin(elevation), math.cos(elevation)])
    # Every corner of every block, shifted by the margin in x and y: a point p is inside a square image
    # when max(|p . x|, |p . up|) <= (distance - p . back) tan_half, so the nearest such distance is exact.
    reach = config.block_half_width_m + OVERVIEW_MARGIN_M
    bottom = -(config.max_hole_depth_m + config.floor_thickness_m)
    corners = np.array([[x, y, z] for x in (-reach, reach) for y in (-reach, reach) for z in (0.0, bottom)])
    points = (config.default_port_positions()[:, None, :] + corners[None]).reshape(-1, 3)
    distance = float(np.max(points @ back + np.maximum(np.abs(points[:, 0]), np.abs(points @ up)) / tan_half))
    target = np.zeros(3)
    position = target + distance * back
    overview = CameraMount("overview", "world", tuple(position.tolist()),
                           _look_at_xyaxes(position, target, (0, 0, 1)), OVERVIEW_FOVY_DEG)
    wrist = CameraMount("wrist", "carrier", WRIST_CAMERA_POS_M,
                        _look_at_xyaxes(WRIST_CAMERA_POS_M, WRIST_CAMERA_TARGET_M, (0, 0, 1)), WRIST_FOVY_DEG)
    return overview, wrist


def _camera_line(mount: CameraMount, indent: str) -> str:
    return (f'{indent}<camera name="{mount.name}" pos="{_fmt(mount.pos)}" xyaxes="{_fmt(mount.xyaxes)}"'
            f' fovy="{mount.fovy_deg:.9g}"/>')


class PortBoxes(NamedTuple):
    """The collision boxes of one port in its own frame (hole centre on the top face at the origin)."""

    pos: object  # (G, 3)
    size: object  # (G, 3) half sizes
    quat: object  # (G, 4) w, x, y, z


def _quat_about(axis: int, angle, xp):
    half = angle / 2
    w, s = xp.cos(half), xp.sin(half)
    zero = xp.zeros_like(s)
    parts = [zero, zero, zero]
    parts[axis] = s
    return xp.stack([w, *parts])


def port_geometry(hole_half_x, hole_half_y, depth, chamfer, *, block_half: float, floor_thickness: float,
                  chamfered: bool, xp=np) -> PortBoxes:
    """The boxes of one port; `xp` is numpy (MJCF) or jax.numpy (per-instance, traced and batched).

    Order: +x, -x, +y, -y lower walls, floor; with `chamfered` then +x, -x, +y, -y upper walls and
    +x, -x, +y, -y bevels. Without a chamfer the walls run the full depth and `chamfer` is ignored.
    """
    hx, hy, depth = xp.asarray(hole_half_x), xp.asarray(hole_half_y), xp.asarray(depth)
    ch = xp.asarray(chamfer) if chamfered else xp.zeros_like(depth)
    L = block_half
    one = xp.ones_like(depth)
    identity = xp.stack([one, 0 * one, 0 * one, 0 * one])

    def box(center, half, quat=identity):
        return xp.stack([xp.asarray(c) * one for c in center]), xp.stack([xp.asarray(h) * one for h in half]), quat

    wall_top = -ch  # lower walls end where the bevel starts
    wall_height = depth - ch
    boxes = [
        box(((hx + L) / 2, 0, wall_top - wall_height / 2), ((L - hx) / 2, L, wall_height / 2)),
        box((-(hx + L) / 2, 0, wall_top - wall_height / 2), ((L - hx) / 2, L, wall_height / 2)),
        box((0, (hy + L) / 2, wall_top - wall_height / 2), (hx, (L - hy) / 2, wall_height / 2)),
        box((0, -(hy + L) / 2, wall_top - wall_height / 2), (hx, (L - hy) / 2, wall_height / 2)),
        box((0, 0, -depth - floor_thickness / 2), (L, L, floor_thickness / 2)),
    ]
    if chamfered:
        ux, uy = hx + ch, hy + ch  # upper walls are set back by the chamfer
        boxes += [
            box(((ux + L) / 2, 0, -ch / 2), ((L - ux) / 2, L, ch / 2)),
            box((-(ux + L) / 2, 0, -ch / 2), ((L - ux) / 2, L, ch / 2)),
            box((0, (uy + L) / 2, -ch / 2), (ux, (L - uy) / 2, ch / 2)),
            box((0, -(uy + L) / 2, -ch / 2), (ux, (L - uy) / 2, ch / 2)),
        ]
        # A bevel box's +z face lies on the 45-degree plane from (h + ch, 0) to (h, -ch); its thickness
        # ch / sqrt(2) fills the corner triangle under that plane and never reaches above z = 0.
        root2 = math.sqrt(2.0)
        half_thick = ch / (2 * root2)
        along = ch / root2  # half the bevel's length across the rim
        inward = half_thick / root2  # centre offset from the bevel plane, per axis
        quarter = math.pi / 4
        boxes += [
            box((hx + ch / 2 + inward, 0, -ch / 2 - inward), (along, hy + ch, half_thick),
                _quat_about(1, -quarter * one, xp)),
            box((-(hx + ch / 2 + inward), 0, -ch / 2 - inward), (along, hy + ch, half_thick),
                _quat_about(1, quarter * one, xp)),
            box((0, hy + ch / 2 + inward, -ch / 2 - inward), (hx + ch, along, half_thick),
                _quat_about(0, quarter * one, xp)),
            box((0, -(hy + ch / 2 + inward), -ch / 2 - inward), (hx + ch, along, half_thick),
                _quat_about(0, -quarter * one, xp)),
        ]
    pos, size, quat = zip(*boxes)
    return PortBoxes(xp.stack(pos), xp.stack(size), xp.stack(quat))


def _fmt(values) -> str:
    return " ".join(f"{float(v):.9g}" for v in np.ravel(values))


def build_mjcf(config: SceneConfig, *, clearance_m: float = 0.0004, hole_depth_m: float = 0.008,
               chamfer_m: float = 0.0005, material: Material = MATERIALS[0]) -> str:
    """The scene as MJCF text, with one default geometry that every instance may override."""
    if not 0 < hole_depth_m <= config.max_hole_depth_m:
        raise ValueError(f"hole_depth_m must be in (0, max_hole_depth_m = {config.max_hole_depth_m}], got {hole_depth_m}")
    a = config.peg_half_width_m
    half = a + clearance_m / 2
    kp = config.servo_stiffness
    # A critically damped servo for the carrier's mass (translation) and armature (rotation).
    inertia = [config.carrier_mass_kg + config.connector_mass_kg + arm for arm in config.carrier_armature[:3]]
    inertia += list(config.carrier_armature[3:])
    kv = [2 * math.sqrt(k * m) for k, m in zip(kp, inertia)]
    solref = f"{material.solref_timeconst_s:.6g} 1"
    solimp = f"{material.solimp_dmin:.6g} 0.99 {material.solimp_width_m:.6g}"
    friction = f"{material.friction:.6g} 0.005 0.0001"
    L = config.block_half_width_m
    overview_camera, wrist_camera = camera_mounts(config)
    lines = [
        '<mujoco model="paco_connector_insertion">',
        f'  <option timestep="{config.timestep_s}" integrator="implicitfast" cone="pyramidal" solver="Newton"'
        f' iterations="{config.solver_iterations}" ls_iterations="{config.line_search_iterations}"/>',
        '  <size memory="4M"/>',
    ]
    if config.max_contact_points > 0:
        lines += ['  <custom>', f'    <numeric name="max_contact_points" data="{config.max_contact_points}"/>',
                  '  </custom>']
    lines += [
        '  <visual><global offwidth="640" offheight="480"/></visual>',
        '  <asset>',
        '    <texture name="grid" type="2d" builtin="checker" rgb1=".35 .38 .42" rgb2=".30 .33 .37" width="64" height="64"/>',
        '    <material name="table" texture="grid" texrepeat="8 8"/>',
        '  </asset>',
        '  <default>',
        f'    <geom type="box" friction="{friction}" solref="{solref}" solimp="{solimp}" condim="3"/>',
        '  </default>',
        '  <worldbody>',
        '    <light pos="0 -0.2 0.4" dir="0 0.4 -1" directional="false"/>',
        _camera_line(overview_camera, "    "),
        f'    <geom name="table" type="plane" size="0.3 0.3 0.01" pos="0 0 {-config.max_hole_depth_m - config.floor_thickness_m:.6g}"'
        ' material="table" contype="0" conaffinity="0"/>',
        f'    <body name="carrier" pos="0 0 {HOME_TIP_HEIGHT_M}" gravcomp="1">',
        f'      <inertial pos="0 0 {config.peg_length_m}" mass="{config.carrier_mass_kg}" diaginertia="1e-3 1e-3 1e-3"/>',
        _camera_line(wrist_camera, "      "),
    ]
    for axis, name in enumerate("xyz"):
        vec = ["0", "0", "0"]
        vec[axis] = "1"
        lines.append(f'      <joint name="slide_{name}" type="slide" axis="{" ".join(vec)}"'
                     f' armature="{config.carrier_armature[axis]}" damping="0"/>')
    for axis, name in enumerate("xyz"):
        vec = ["0", "0", "0"]
        vec[axis] = "1"
        lines.append(f'      <joint name="hinge_{name}" type="hinge" axis="{" ".join(vec)}"'
                     f' armature="{config.carrier_armature[3 + axis]}" damping="0"/>')
    lines += [
        '      <body name="connector">',
        f'        <geom name="peg" size="{a} {a} {config.peg_length_m / 2}" pos="0 0 {config.peg_length_m / 2}"'
        f' mass="{config.connector_mass_kg}" rgba="{_fmt(material.rgba)}" contype="1" conaffinity="0"/>',
        f'        <site name="wrist" pos="0 0 {config.peg_length_m}" size="0.002"/>',
        '        <site name="tip" pos="0 0 0" size="0.001"/>',
        '      </body>',
        '    </body>',
    ]
    positions = config.default_port_positions()
    boxes = port_geometry(half, half, hole_depth_m, chamfer_m, block_half=L,
                          floor_thickness=config.floor_thickness_m, chamfered=config.chamfered)
    def port_body(name, position, rgba, collides):
        # A visual port slot never collides; the collider is the one port of collision boxes, invisible.
        contact = 'contype="0" conaffinity="1" group="3"' if collides else 'contype="0" conaffinity="0"'
        lines.append(f'    <body name="{name}" mocap="true" pos="{_fmt(position)}">')
        for g in range(config.geoms_per_port):
            lines.append(f'      <geom name="{name}_g{g}" pos="{_fmt(boxes.pos[g])}" size="{_fmt(boxes.size[g])}"'
                         f' quat="{_fmt(boxes.quat[g])}" rgba="{rgba}" {contact}/>')
        lines.append(f'      <site name="{name}_mouth" pos="0 0 0" size="0.001"/>')
        lines.append('    </body>')

    for p in range(config.num_ports):
        port_body(f"port{p}", positions[p], _fmt(PORT_COLOURS[p]), collides=False)
    port_body("collider", positions[0], "0 0 0 0", collides=True)
    lines += ['  </worldbody>', '  <actuator>']
    for i, name in enumerate(["slide_x", "slide_y", "slide_z", "hinge_x", "hinge_y", "hinge_z"]):
        lines.append(f'    <position name="servo_{name}" joint="{name}" kp="{kp[i]:.6g}" kv="{kv[i]:.6g}"/>')
    lines += [
        '  </actuator>',
        '  <sensor>',
        '    <force name="wrist_force" site="wrist"/>',
        '    <torque name="wrist_torque" site="wrist"/>',
        '  </sensor>',
        '</mujoco>',
    ]
    return "\n".join(lines)


def compile_scene(config: SceneConfig, **defaults):
    """Compile `build_mjcf(config, **defaults)` with C MuJoCo; the MJX model is `mjx.put_model` of this."""
    import mujoco

    return mujoco.MjModel.from_xml_string(build_mjcf(config, **defaults))

