"""Where the port slots appear in the cameras: the pinhole geometry the model's slot pixels come from.

Owns `PinholeCamera` and `CameraGeometry` (the overview camera fixed in the world, the wrist camera on the
carrier, whose origin is the connector tip), `camera_geometry_from_mounts` (from `envs.scene.CameraMount`-like
objects: `.pos`, `.xyaxes`, `.fovy_deg`), `xmat_from_xyaxes`, `carrier_rotation`, `wrist_camera_pose`,
`project` and `pixel_rays`, `slot_pixels` (believed ports -> (column, row) in each view), and
`geometry_to_dict` / `geometry_from_dict` (the JSON a manifest and a checkpoint carry). Every function
works on numpy arrays (numpy out) and on JAX arrays, traced or not (JAX out), with leading batch axes; it
imports no MuJoCo and no torch.

Conventions are `envs.camera`'s (branch camera), which are MuJoCo's: a camera looks along -z of its frame
with +y up; `xmat`'s columns are its axes in the parent frame; the vertical field of view is `fovy`, the
horizontal follows from width / height; row 0 is the top of the image; pixel (c, r) spans [c, c + 1) x
[r, r + 1), so a point on the ray through pixel c's centre projects to c + 0.5. `project` computes what
`envs.camera.project` computes, with batch axes in front, and `pixel_rays` what `envs.camera.pixel_rays` does:
envs.camera imports MuJoCo at module level, which the robot's proposal service must not need for a
projection, so the few lines are written here again and held to envs.camera's by tests/test_vla_model.py
(`test_the_slot_pixels_are_envs_camera_projections_of_the_scene_cameras`: the family scene's cameras as C
MuJoCo places them, at random carrier poses; and the project / pixel_rays round trip).

The carrier's pose is the tip pose `(x, y, z, rx, ry, rz)` of `envs.insertion.InsertionEnv.tip_pose`: slide
joints then hinges about x, y and z in that order in one body, so its rotation is Rx(rx) Ry(ry) Rz(rz).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def _xp(*values):
    return jnp if any(isinstance(v, jax.Array) for v in values) else np


class PinholeCamera(NamedTuple):
    """One camera: its pose in its parent frame (world for the overview, the carrier for the wrist) and its
    image. `position` (3,) m, `xmat` (3, 3) columns = the camera's x (right), y (up), z (backwards) axes."""

    position: np.ndarray
    xmat: np.ndarray
    fovy_deg: float
    height: int
    width: int

    @property
    def tan_half_fovy(self) -> float:
        return math.tan(math.radians(self.fovy_deg) / 2)


class CameraGeometry(NamedTuple):
    """The two views a proposal is made from: `overview` in world coordinates, `wrist` in the carrier's."""

    overview: PinholeCamera
    wrist: PinholeCamera


def xmat_from_xyaxes(xyaxes) -> np.ndarray:
    """(3, 3) columns x, y, z of a MuJoCo `xyaxes` (x normalised, y made orthogonal to it and normalised)."""
    xyaxes = np.asarray(xyaxes, np.float64).reshape(6)
    x = xyaxes[:3] / np.linalg.norm(xyaxes[:3])
    y = xyaxes[3:] - (xyaxes[3:] @ x) * x
    y /= np.linalg.norm(y)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def camera_geometry_from_mounts(overview_mount, wrist_mount, *, overview_size, wrist_size) -> CameraGeometry:
    """From `envs.scene.camera_mounts(scene_config)` (objects with `.pos`, `.xyaxes`, `.fovy_deg`; the
    overview in the world, the wrist in the carrier's frame) and the rendered (height, width) of each."""
    def camera(mount, size):
        height, width = (int(v) for v in size)
        return PinholeCamera(np.asarray(mount.pos, np.float64).reshape(3), xmat_from_xyaxes(mount.xyaxes),
                             float(mount.fovy_deg), height, width)
    return CameraGeometry(camera(overview_mount, overview_size), camera(wrist_mount, wrist_size))


def carrier_rotation(angles):
    """(..., 3, 3) Rx(rx) Ry(ry) Rz(rz) of (..., 3) hinge angles (rad)."""
    xp = _xp(angles)
    rx, ry, rz = angles[..., 0], angles[..., 1], angles[..., 2]
    zero, one = xp.zeros_like(rx), xp.ones_like(rx)

    def matrix(rows):
        return xp.stack([xp.stack(row, axis=-1) for row in rows], axis=-2)

    cx, sx, cy, sy, cz, sz = xp.cos(rx), xp.sin(rx), xp.cos(ry), xp.sin(ry), xp.cos(rz), xp.sin(rz)
    rot_x = matrix([[one, zero, zero], [zero, cx, -sx], [zero, sx, cx]])
    rot_y = matrix([[cy, zero, sy], [zero, one, zero], [-sy, zero, cy]])
    rot_z = matrix([[cz, -sz, zero], [sz, cz, zero], [zero, zero, one]])
    return rot_x @ rot_y @ rot_z


def wrist_camera_pose(wrist: PinholeCamera, tip_pose):
    """(position (..., 3), xmat (..., 3, 3)) of the wrist camera in the world for a tip pose (..., 6)."""
    xp = _xp(tip_pose)
    rotation = carrier_rotation(tip_pose[..., 3:6])
    mount_position = xp.asarray(wrist.position, tip_pose.dtype)
    mount_xmat = xp.asarray(wrist.xmat, tip_pose.dtype)
    position = tip_pose[..., :3] + (rotation @ mount_position[:, None])[..., 0]
    return position, rotation @ mount_xmat


def project(camera: PinholeCamera, camera_position, camera_xmat, points):
    """(..., P, 2) continuous pixel coordinates (column, row) of world `points` (..., P, 3) in `camera` placed
    at `camera_position` (..., 3) with axes `camera_xmat` (..., 3, 3) (`envs.camera.project`, with the
    batch axes in front). Points behind the camera give meaningless values (their depth is <= 0)."""
    xp = _xp(camera_position, camera_xmat, points)
    local = (points - camera_position[..., None, :]) @ camera_xmat  # rows R^T (p - c)
    depth = -local[..., 2]
    tan_y = camera.tan_half_fovy
    tan_x = tan_y * camera.width / camera.height
    column = (local[..., 0] / (depth * tan_x) + 1) * camera.width / 2
    row = (1 - local[..., 1] / (depth * tan_y)) * camera.height / 2
    return xp.stack([column, row], axis=-1)


def pixel_offsets(camera: PinholeCamera) -> np.ndarray:
    """(H, W, 2) float64 (u, v) of each pixel centre: its ray in the camera frame is (u, v, -1)."""
    tan_y = camera.tan_half_fovy
    tan_x = tan_y * camera.width / camera.height
    u = (2 * (np.arange(camera.width) + 0.5) / camera.width - 1) * tan_x
    v = (1 - 2 * (np.arange(camera.height) + 0.5) / camera.height) * tan_y
    grid_u, grid_v = np.meshgrid(u, v)
    return np.stack([grid_u, grid_v], axis=-1)


def pixel_rays(camera: PinholeCamera, camera_xmat):
    """(..., H, W, 3) world directions of every pixel's ray through its centre for camera axes (..., 3, 3);
    each has a unit component along the optical axis, so `position + depth * direction` is the point at
    that depth (`envs.camera.pixel_rays`)."""
    xp = _xp(camera_xmat)
    offsets = xp.asarray(pixel_offsets(camera), camera_xmat.dtype)
    x_axis = camera_xmat[..., None, None, :, 0]
    y_axis = camera_xmat[..., None, None, :, 1]
    z_axis = camera_xmat[..., None, None, :, 2]
    return offsets[..., :1] * x_axis + offsets[..., 1:] * y_axis - z_axis


def slot_pixels(geometry: CameraGeometry, believed_ports, tip_pose):
    """(overview (..., P, 2), wrist (..., P, 2)) pixel coordinates of believed mouths (..., P, 3) in world
    coordinates, for the carrier at `tip_pose` (..., 6)."""
    xp = _xp(believed_ports, tip_pose)
    dtype = believed_ports.dtype
    overview = geometry.overview
    overview_position = xp.broadcast_to(xp.asarray(overview.position, dtype), tip_pose.shape[:-1] + (3,))
    overview_xmat = xp.broadcast_to(xp.asarray(overview.xmat, dtype), tip_pose.shape[:-1] + (3, 3))
    wrist_position, wrist_xmat = wrist_camera_pose(geometry.wrist, tip_pose)
    return (project(overview, overview_position, overview_xmat, believed_ports),
            project(geometry.wrist, wrist_position, wrist_xmat, believed_ports))


def geometry_to_dict(geometry: CameraGeometry) -> dict:
    """A JSON-able dict of `geometry` (shard manifests and checkpoint headers carry it)."""
    return {name: {"position": np.asarray(camera.position, float).tolist(),
                   "xmat": np.asarray(camera.xmat, float).tolist(), "fovy_deg": float(camera.fovy_deg),
                   "height": int(camera.height), "width": int(camera.width)}
            for name, camera in zip(CameraGeometry._fields, geometry)}


def geometry_from_dict(fields: dict) -> CameraGeometry:
    """The inverse of `geometry_to_dict`; a ValueError naming what is missing or malformed."""
    cameras = []
    for name in CameraGeometry._fields:
        if name not in fields:
            raise ValueError(f"camera geometry: no {name!r} camera in {sorted(fields)}")
        entry = fields[name]
        try:
            position = np.asarray(entry["position"], np.float64).reshape(3)
            xmat = np.asarray(entry["xmat"], np.float64).reshape(3, 3)
            camera = PinholeCamera(position, xmat, float(entry["fovy_deg"]), int(entry["height"]), int(entry["width"]))
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"camera geometry: {name!r} needs position (3,), xmat (3, 3), fovy_deg, height, "
                             f"width; got {entry!r}") from error
        if not np.allclose(xmat.T @ xmat, np.eye(3), atol=1e-6):
            raise ValueError(f"camera geometry: {name!r} xmat is not a rotation")
        cameras.append(camera)
    return CameraGeometry(*cameras)
