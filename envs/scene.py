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
  not 52 per port; by default the step collides only the 6 of its 13 boxes nearest the connector,
  `collide_pairs` and `envs.contact`, exact while no other box can touch). MJX collides box-box well; it has
  no cylinder-box pair, so every collision geom is a box.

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
# The EV charging gun's part (`EV_GUN_SCENE`), after the three connector materials so their indices stay:
# a moulded plug housing in the inlet's shroud (friction 0.25, between PA66 on PA66 and PBT), the same contact
# softness as the plastic part, and a press fit of the nose across x that stands in for what makes a charging
# plug need force, the contact springs and the seal (a box world has no springs): 150 um of interference.
# Measured in C MuJoCo with a 2000 N/m axial spring pushing at 20 mm/s (tests/test_ev.py): the push peaks
# at ~36-40 N as the nose passes the chamfer's foot (median ~20 N over the stroke); 80 um gave ~11 N and
# 300 um jammed at 67 N. MuJoCo's friction is regularised (a contact creeps below its Coulomb limit), so the
# resistance grows with the push's rate: a slow, soft push slides in at a few N. ~40 N at the task's speed is
# the "tens of N" an IEC 62196 / CCS coupler takes, below the 100 N that
# IEC 62196-1 allows for inserting a vehicle coupler (as we read its clause on insertion and withdrawal
# forces; not checked against the standard's text here). Admissible: 150 N held (ours: half again that cap;
# a push past it is a jam against the inlet, not an insertion).
EV_INLET = Material("ev_inlet", 0.25, 0.020, 0.30, 0.0020, (0.12, 0.12, 0.13, 1.0), 0.35, 150.0, 0.00015)
CONNECTOR_MATERIALS = MATERIALS  # the connector scene's parts (rubber, plastic, metal): what its tasks draw from
MATERIALS = MATERIALS + (EV_INLET,)
EV_MATERIAL = len(CONNECTOR_MATERIALS)  # the EV gun's index into MATERIALS
MATERIAL_NAMES = tuple(m.name for m in MATERIALS)

# The culled contact step's default k (`SceneConfig.collide_pairs`, `envs.contact`): on the seeded nominal (48)
# and oracle (24) trials of benchmarks/contact_variants.py no substep had more than 6 of the chamfered port's 13
# boxes within the face-axis test of the connector (so it computed what every pair computes), while with k = 4,
# 14 of the 24 oracle trials had substeps with more; at 6 a rollout ran 1.68x every pair's rate on the CPU
# (interleaved; BENCHMARKS.md, "Contact work on the CPU").
AUTO_COLLIDE_PAIRS = 6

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
    # MJX: collide the connector with only the k collider boxes nearest it (`envs.contact`; 0: every pair, MJX's
    # own driver). Exact while at most k boxes can touch (`Outcome.contact_overflow` counts the substeps that broke
    # it). -1: `AUTO_COLLIDE_PAIRS` where the scene allows it (no pins, no max_contact_points, more boxes), else 0.
    collide_pairs: int = -1
    cone: str = "pyramidal"  # friction cone: "pyramidal" (4 rows per condim-3 contact) or "elliptic" (3 rows)
    # Pins (the EV charging gun, `EV_GUN_SCENE`): x offsets of square pins on the connector's front face, on a
    # line along x through its axis; () is the plain box peg. With pins the tip (TCP) is at the pins' tips,
    # the peg (the gun's nose) starts `pin_length_m` above it, and every port's floor is a plate
    # `pin_hole_depth_m` thick with one hole per pin (`pin_clearance_m` wider than the pin), a bottom under it.
    pins: tuple = ()
    pin_half_width_m: float = 0.0025
    pin_length_m: float = 0.012
    pin_hole_depth_m: float = 0.011
    pin_clearance_m: float = 0.0008
    pin_mass_kg: float = 0.01
    # The wrist camera's bracket on the carrier and its aim point, in the tip's frame (`camera_mounts`).
    wrist_camera_pos_m: tuple = (-0.025, -0.025, 0.040)
    wrist_camera_target_m: tuple = (-0.002, -0.002, -0.002)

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
        if not (isinstance(self.collide_pairs, int) and -1 <= self.collide_pairs <= self.geoms_per_port):
            fail("collide_pairs", f"-1 (auto) or an integer in [0, geoms_per_port = {self.geoms_per_port}]",
                 self.collide_pairs)
        if self.collide_pairs > 0 and (self.pins or self.max_contact_points != -1):
            fail("collide_pairs", "0 or -1 with pins or max_contact_points (it sizes the contacts itself)",
                 self.collide_pairs)
        if self.cone not in ("pyramidal", "elliptic"):
            fail("cone", '"pyramidal" or "elliptic"', self.cone)
        if not isinstance(self.pins, tuple) or not all(isinstance(x, (int, float)) and math.isfinite(x)
                                                      for x in self.pins):
            fail("pins", "a tuple of finite x offsets (m)", self.pins)
        if self.pins:
            for name in ("pin_half_width_m", "pin_length_m", "pin_hole_depth_m", "pin_clearance_m", "pin_mass_kg"):
                value = getattr(self, name)
                if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                    fail(name, "a finite number > 0", value)
            xs = sorted(self.pins)
            hole = self.pin_half_width_m + self.pin_clearance_m / 2
            if any(b - a <= 2 * hole + 0.001 for a, b in zip(xs, xs[1:])) or list(self.pins) != xs:
                fail("pins", f"ascending and more than 2 pin holes ({2 * hole:g} m) + 1 mm apart", self.pins)
            if max(abs(x) for x in xs) + hole >= self.peg_half_width_m - 0.001:
                fail("pins", "within the connector's face (|x| + pin hole half width < peg_half_width_m - 1 mm)",
                     self.pins)
            if not self.pin_hole_depth_m < self.pin_length_m:
                fail("pin_hole_depth_m", f"< pin_length_m = {self.pin_length_m} (the pins bottom, not the nose)",
                     self.pin_hole_depth_m)
            if not self.pin_length_m < self.peg_length_m:
                fail("pin_length_m", f"< peg_length_m = {self.peg_length_m}", self.pin_length_m)
        for name in ("wrist_camera_pos_m", "wrist_camera_target_m"):
            value = getattr(self, name)
            if not (isinstance(value, tuple) and len(value) == 3 and all(math.isfinite(v) for v in value)):
                fail(name, "a tuple of 3 finite numbers (m)", value)

    @property
    def geoms_per_port(self) -> int:
        floor = len(self.pins) + 4 if self.pins else 1  # a pin plate: 2 strips, a segment per gap, a bottom
        return 4 + floor + (8 if self.chamfered else 0)

    @property
    def pairs_collided(self) -> int:
        """The k of `collide_pairs` that the step uses (0: every pair, through MJX's own collision driver)."""
        if self.collide_pairs >= 0:
            return self.collide_pairs
        if self.pins or self.max_contact_points != -1 or self.geoms_per_port <= AUTO_COLLIDE_PAIRS:
            return 0
        return AUTO_COLLIDE_PAIRS

    @property
    def pin_hole_half_m(self) -> float:
        return self.pin_half_width_m + self.pin_clearance_m / 2

    def port_boxes(self, hole_half_x, hole_half_y, depth, chamfer, xp=np) -> "PortBoxes":
        """`port_geometry` with this scene's block, floor and pin plate."""
        return port_geometry(hole_half_x, hole_half_y, depth, chamfer, block_half=self.block_half_width_m,
                             floor_thickness=self.floor_thickness_m, chamfered=self.chamfered, pins=self.pins,
                             pin_hole_half=self.pin_hole_half_m, pin_hole_depth=self.pin_hole_depth_m, xp=xp)

    def port_conaffinity(self) -> tuple:
        """Per box of the collider (`port_geometry`'s order), the contact bits it collides with: bit 0 the
        connector (its nose), bit k + 1 pin k. Walls and bevels meet the nose; the pin plate meets the pins, each
        pin only the boxes around its own hole (its plate segments, the strips, the bottom), so the pins add
        five box pairs each, not a plate's worth."""
        walls = [1] * 4
        if not self.pins:
            return tuple(walls + [1] + [1] * (8 if self.chamfered else 0))
        every_pin = sum(1 << (k + 1) for k in range(len(self.pins)))
        segments = [(1 << j if j >= 1 else 0) | (1 << (j + 1) if j < len(self.pins) else 0)
                    for j in range(len(self.pins) + 1)]  # segment j lies between holes j - 1 and j
        return tuple(walls + [every_pin, every_pin] + segments + [every_pin] + [1] * (8 if self.chamfered else 0))

    @property
    def collider_mocap(self) -> int:
        """The collider's mocap index: after the `num_ports` port slots."""
        return self.num_ports

    def default_port_positions(self) -> np.ndarray:
        """(num_ports, 3): ports on a line along x, centred on the origin, top faces at z = 0."""
        offsets = (np.arange(self.num_ports) - (self.num_ports - 1) / 2) * self.port_spacing_m
        return np.stack([offsets, np.zeros(self.num_ports), np.zeros(self.num_ports)], axis=1)


# The EV charging-gun transfer task (the paper's larger plug): a 1.0 kg gun whose 28 mm square nose enters a
# 20 mm deep shroud with a 1.5-2.5 mm chamfer, then three 5 mm square pins (our line of the Combo 2 inlet's
# two DC contacts and its earth; the real layout is round and the real gun has the sockets, the inlet the
# pins: mirrored here so the moving body has no holes) enter 11 mm deep pin holes with 0.8 mm clearance; it
# counts as inserted with the pins 8 mm in (28 mm below the mouth: `paco_jax.constants.EV_GUN_REFERENCE`).
# Sizes are ours, of the order of a Type 2 / CCS2 plug (a ~55 mm face, contacts of 3-9 mm, ~25 mm of travel);
# the mass is a gun with a short cable's share (the AUBO-i5 carries 5 kg).
EV_GUN_SCENE = SceneConfig(num_ports=1, peg_half_width_m=0.014, peg_length_m=0.060, connector_mass_kg=1.0,
                           block_half_width_m=0.030, floor_thickness_m=0.004, max_hole_depth_m=0.024,
                           port_spacing_m=0.080, pins=(-0.008, 0.0, 0.008), pin_half_width_m=0.0025,
                           pin_length_m=0.012, pin_hole_depth_m=0.011, pin_clearance_m=0.0008,
                           wrist_camera_pos_m=(-0.045, -0.045, 0.075), wrist_camera_target_m=(0.0, 0.0, -0.008))
TASK_SCENES = {"connector": SceneConfig(), "ev-gun": EV_GUN_SCENE}  # the twin's tasks, by name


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
WRIST_CAMERA_POS_M = SceneConfig.wrist_camera_pos_m  # (the default SceneConfig's bracket)
WRIST_CAMERA_TARGET_M = SceneConfig.wrist_camera_target_m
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
    bottom = -(config.max_hole_depth_m + config.floor_thickness_m + (config.pin_hole_depth_m if config.pins else 0))
    corners = np.array([[x, y, z] for x in (-reach, reach) for y in (-reach, reach) for z in (0.0, bottom)])
    points = (config.default_port_positions()[:, None, :] + corners[None]).reshape(-1, 3)
    distance = float(np.max(points @ back + np.maximum(np.abs(points[:, 0]), np.abs(points @ up)) / tan_half))
    target = np.zeros(3)
    position = target + distance * back
    overview = CameraMount("overview", "world", tuple(position.tolist()),
                           _look_at_xyaxes(position, target, (0, 0, 1)), OVERVIEW_FOVY_DEG)
    wrist = CameraMount("wrist", "carrier", config.wrist_camera_pos_m,
                        _look_at_xyaxes(config.wrist_camera_pos_m, config.wrist_camera_target_m, (0, 0, 1)),
                        WRIST_FOVY_DEG)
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
                  chamfered: bool, pins: tuple = (), pin_hole_half: float = 0.0, pin_hole_depth: float = 0.0,
                  xp=np) -> PortBoxes:
    """The boxes of one port; `xp` is numpy (MJCF) or jax.numpy (per-instance, traced and batched).

    Order: +x, -x, +y, -y lower walls, floor; with `chamfered` then +x, -x, +y, -y upper walls and
    +x, -x, +y, -y bevels. Without a chamfer the walls run the full depth and `chamfer` is ignored.
    With `pins` (static x offsets) the floor is a pin plate `pin_hole_depth` thick under the hole, with a
    square hole of half width `pin_hole_half` per pin: +y and -y strips (the full block), the segments
    between the holes along x (outermost first at -x), then a bottom `floor_thickness` thick under it all.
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
    ]
    if pins:
        h, plate = pin_hole_half, pin_hole_depth
        z = -depth - plate / 2
        boxes += [box((0, (h + L) / 2, z), (L, (L - h) / 2, plate / 2)),
                  box((0, -(h + L) / 2, z), (L, (L - h) / 2, plate / 2))]
        edges = [-L] + [e for x in pins for e in (x - h, x + h)] + [L]
        for left, right in zip(edges[::2], edges[1::2]):
            boxes.append(box(((left + right) / 2, 0, z), ((right - left) / 2, h, plate / 2)))
        boxes.append(box((0, 0, -depth - plate - floor_thickness / 2), (L, L, floor_thickness / 2)))
    else:
        boxes.append(box((0, 0, -depth - floor_thickness / 2), (L, L, floor_thickness / 2)))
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
               chamfer_m: float = 0.0005, material: Material = MATERIALS[0], interference_m: float = 0.0) -> str:
    """The scene as MJCF text, with one default geometry that every instance may override. With
    `interference_m` > 0 the hole is that much narrower than the connector across x (a press fit, as
    `envs.families` and `envs.ev` make it per instance), `clearance_m` wider across y."""
    if not 0 < hole_depth_m <= config.max_hole_depth_m:
        raise ValueError(f"hole_depth_m must be in (0, max_hole_depth_m = {config.max_hole_depth_m}], got {hole_depth_m}")
    if not 0 <= interference_m < 0.001:
        raise ValueError(f"interference_m must be in [0, 0.001) m, got {interference_m}")
    a = config.peg_half_width_m
    half = a + clearance_m / 2
    half_x = a - interference_m if interference_m > 0 else half
    kp = config.servo_stiffness
    # A critically damped servo for the carrier's mass (translation) and armature (rotation).
    inertia = [config.carrier_mass_kg + config.connector_mass_kg + arm for arm in config.carrier_armature[:3]]
    inertia += list(config.carrier_armature[3:])
    kv = [2 * math.sqrt(k * m) for k, m in zip(kp, inertia)]
    solref = f"{material.solref_timeconst_s:.6g} 1"
    solimp = f"{material.solimp_dmin:.6g} 0.99 {material.solimp_width_m:.6g}"
    friction = f"{material.friction:.6g} 0.005 0.0001"
    table_z = -(config.max_hole_depth_m + config.floor_thickness_m + (config.pin_hole_depth_m if config.pins else 0))
    overview_camera, wrist_camera = camera_mounts(config)
    lines = [
        '<mujoco model="paco_connector_insertion">',
        f'  <option timestep="{config.timestep_s}" integrator="implicitfast" cone="{config.cone}" solver="Newton"'
        f' iterations="{config.solver_iterations}" ls_iterations="{config.line_search_iterations}"/>',
        '  <size memory="4M"/>',
    ]
    # MJX sizes its contact (and constraint) arrays by this; C MuJoCo ignores it. With `collide_pairs` the
    # culled step fills them with the nearest boxes' points (`envs.contact`).
    max_contact_points = 4 * config.pairs_collided if config.pairs_collided else config.max_contact_points
    if max_contact_points > 0:
        lines += ['  <custom>', f'    <numeric name="max_contact_points" data="{max_contact_points}"/>',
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
        f'    <geom name="table" type="plane" size="0.3 0.3 0.01" pos="0 0 {table_z:.6g}"'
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
    ]
    nose = config.pin_length_m if config.pins else 0.0  # the peg (nose) starts above the pins
    nose_half = (config.peg_length_m - nose) / 2
    peg_mass = config.connector_mass_kg - len(config.pins) * config.pin_mass_kg
    lines += [
        f'        <geom name="peg" size="{a} {a} {nose_half:.9g}" pos="0 0 {nose + nose_half:.9g}"'
        f' mass="{peg_mass:.9g}" rgba="{_fmt(material.rgba)}" contype="1" conaffinity="0"/>',
    ]
    pin_rgba = "0.78 0.62 0.35 1"  # brass-coloured contacts
    for k, x in enumerate(config.pins):
        pin = config.pin_half_width_m
        lines.append(f'        <geom name="pin{k}" size="{pin:.9g} {pin:.9g} {nose / 2:.9g}" pos="{x:.9g} 0 {nose / 2:.9g}"'
                     f' mass="{config.pin_mass_kg:.9g}" rgba="{pin_rgba}" contype="{1 << (k + 1)}" conaffinity="0"/>')
    lines += [
        f'        <site name="wrist" pos="0 0 {config.peg_length_m}" size="0.002"/>',
        '        <site name="tip" pos="0 0 0" size="0.001"/>',
        '      </body>',
        '    </body>',
    ]
    positions = config.default_port_positions()
    boxes = config.port_boxes(half_x, half, hole_depth_m, chamfer_m)
    bits = config.port_conaffinity()

    def port_body(name, position, rgba, collides):
        # A visual port slot never collides; the collider is the one port of collision boxes, invisible.
        lines.append(f'    <body name="{name}" mocap="true" pos="{_fmt(position)}">')
        for g in range(config.geoms_per_port):
            contact = f'contype="0" conaffinity="{bits[g]}" group="3"' if collides else 'contype="0" conaffinity="0"'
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

