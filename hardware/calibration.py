"""Bias and tool-gravity compensation of a wrist F/T sensor, fitted from static poses by least squares.

Owns the rotation helpers (`rotvec_to_matrix`, `as_rotation_matrices`), the fit (`calibrate`), the result
(`Calibration`: compensation, JSON save/load with every field validated) and nothing else: it reads raw
samples from any `hardware.interfaces.ForceTorqueSensor` and poses from any `Robot`, and does no I/O beyond
its own file. No JAX here.

Model. In a static pose the sensor reads its bias plus the weight of the tool hanging on it:

    force  = bias_f + m u,                 u = R_s^T g   (gravity in the sensor frame)
    torque = bias_t + c x (m u) = bias_t - [u]_x (m c),

with g the gravity vector in the robot base frame (default (0, 0, -9.80665) m/s^2), R_s = R_tcp R_mount the
sensor's orientation in the base frame (R_tcp from the robot's TCP rotation vector, R_mount the fixed
rotation of the sensor frame in the TCP frame, identity by default), m the tool mass and c its centre of
mass in the sensor frame. Linear in the ten unknowns (bias_f, bias_t, m, m c), so N poses give 6N equations
solved by `numpy.linalg.lstsq`. The contact wrench is then the reading minus bias minus gravity wrench.

Identifiability: turning the tool about the vertical does not move gravity in the sensor frame and tells
nothing, and the torque rows see m c only through [u]_x, which is blind along u. So the fit needs at least
three poses with clearly different gravity directions u (e.g. tool down, then tilted ~30-90 deg about two
different horizontal axes; six poses with gravity along +-x, +-y, +-z of the sensor are ideal). `calibrate`
checks the condition number of the column-equilibrated design matrix (1 for those six poses, ~2.4 for
three orthogonal ones, ~800 for four poses tilted only 0.1 rad) against `max_condition` (default 1000) and
refuses the fit beyond it.

Signs: the fit takes the sensor's own sign convention as it comes; a sensor that reports the reaction on
itself rather than the load on the tool yields a negative `mass_kg`, and the compensation is still exact.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from typing import Optional

import numpy as np

from hardware.interfaces import WrenchSample

STANDARD_GRAVITY_M_S2 = (0.0, 0.0, -9.80665)
DEFAULT_MAX_CONDITION = 1.0e3
MIN_POSES = 3
MAX_CENTER_OF_MASS_M = 1.0  # a centre of mass farther from the sensor than this means the poses lied
FILE_FORMAT = "paco-jax/ft-calibration"
FILE_VERSION = 1
_ORTHONORMAL_TOLERANCE = 1e-6
FIELD_NAMES = ("format", "version", "bias_n_nm", "mass_kg", "center_of_mass_m", "gravity_m_s2",
               "sensor_rotation_in_tcp", "pose_count", "condition_number", "residual_force_rms_n",
               "residual_torque_rms_nm")


def rotvec_to_matrix(rotvec) -> np.ndarray:
    """Rotation vector(s) (..., 3) [rad] -> rotation matrices (..., 3, 3) (Rodrigues, exact near zero)."""
    rotvec = np.asarray(rotvec, dtype=np.float64)
    if rotvec.shape[-1:] != (3,):
        raise ValueError(f"rotvec must have shape (..., 3), got {rotvec.shape}")
    angle = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    skew = _skew(rotvec)
    small = angle < 1e-4
    safe = np.where(small, 1.0, angle)
    # sin(a)/a and (1 - cos(a))/a^2, by their Taylor series where a is tiny (no 0/0, no cancellation)
    first = np.where(small, 1.0 - angle**2 / 6.0, np.sin(safe) / safe)
    second = np.where(small, 0.5 - angle**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + first * skew + second * (skew @ skew)


def as_rotation_matrices(rotations, name: str = "rotations") -> np.ndarray:
    """(N, 3) rotation vectors or (N, 3, 3) rotation matrices -> checked (N, 3, 3) matrices."""
    rotations = np.asarray(rotations, dtype=np.float64)
    if rotations.ndim == 2 and rotations.shape[1] == 3:
        if not np.all(np.isfinite(rotations)):
            raise ValueError(f"{name}: rotation vector {_first_bad_row(rotations)} is not finite")
        return rotvec_to_matrix(rotations)
    if rotations.ndim != 3 or rotations.shape[1:] != (3, 3):
        raise ValueError(f"{name} must be (N, 3) rotation vectors or (N, 3, 3) matrices, got {rotations.shape}")
    if not np.all(np.isfinite(rotations)):
        raise ValueError(f"{name}: matrix {_first_bad_row(rotations.reshape(len(rotations), -1))} is not finite")
    error = np.abs(np.swapaxes(rotations, 1, 2) @ rotations - np.eye(3)).max(axis=(1, 2))
    bad = np.flatnonzero((error > _ORTHONORMAL_TOLERANCE) | (np.linalg.det(rotations) <= 0))
    if bad.size:
        raise ValueError(f"{name}[{bad[0]}] is not a rotation (|R^T R - I| = {error[bad[0]]:.2e}, limit "
                         f"{_ORTHONORMAL_TOLERANCE:g}, or det <= 0)")
    return rotations


def _first_bad_row(rows: np.ndarray) -> int:
    return int(np.flatnonzero(~np.all(np.isfinite(rows), axis=1))[0])


def _skew(vectors: np.ndarray) -> np.ndarray:
    x, y, z = np.moveaxis(vectors, -1, 0)
    zero = np.zeros_like(x)
    return np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)


def _gravity_in_sensor(rotations: np.ndarray, gravity: np.ndarray, mount: np.ndarray) -> np.ndarray:
    """u = (R_tcp R_mount)^T g for each pose: (N, 3)."""
    sensor = rotations @ mount
    return np.einsum("nji,j->ni", sensor, gravity)


def design_matrix(gravity_sensor: np.ndarray) -> np.ndarray:
    """The (6N, 10) matrix mapping (bias_f, bias_t, m, m c) to the N stacked static wrenches."""
    count = len(gravity_sensor)
    rows = np.zeros((count, 6, 10))
    rows[:, 0:3, 0:3] = np.eye(3)
    rows[:, 3:6, 3:6] = np.eye(3)
    rows[:, 0:3, 6] = gravity_sensor
    rows[:, 3:6, 7:10] = -_skew(gravity_sensor)
    return rows.reshape(6 * count, 10)


def equilibrated_condition(matrix: np.ndarray) -> float:
    """Condition number after scaling every column to unit norm (units drop out); inf if a column is zero."""
    norms = np.linalg.norm(matrix, axis=0)
    if np.any(norms == 0):
        return math.inf
    singular = np.linalg.svd(matrix / norms, compute_uv=False)
    return math.inf if singular[-1] == 0 else float(singular[0] / singular[-1])


@dataclasses.dataclass(frozen=True)
class Calibration:
    """A fitted bias and tool load. Wrenches in N and N m in the sensor frame; lengths in m; gravity in the
    robot base frame. `pose_count`, `condition_number` and the residual RMS describe the fit's quality."""

    bias_n_nm: np.ndarray  # (6,) Fx, Fy, Fz [N], Tx, Ty, Tz [N m]
    mass_kg: float
    center_of_mass_m: np.ndarray  # (3,) sensor frame
    gravity_m_s2: np.ndarray = dataclasses.field(default_factory=lambda: np.array(STANDARD_GRAVITY_M_S2))
    sensor_rotation_in_tcp: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    pose_count: int = 0
    condition_number: float = math.nan
    residual_force_rms_n: float = math.nan
    residual_torque_rms_nm: float = math.nan

    def __post_init__(self):
        for name, shape in (("bias_n_nm", (6,)), ("center_of_mass_m", (3,)), ("gravity_m_s2", (3,)),
                            ("sensor_rotation_in_tcp", (3, 3))):
            value = np.array(getattr(self, name), dtype=np.float64)
            if value.shape != shape:
                raise ValueError(f"Calibration.{name} must have shape {shape}, got {value.shape}")
            value.flags.writeable = False  # frozen means frozen: no one edits a shared calibration in place
            object.__setattr__(self, name, value)

    def gravity_wrench(self, rotation) -> np.ndarray:
        """The tool's weight as the sensor sees it at TCP `rotation` ((3,) rotation vector or (3, 3))."""
        tcp = _one_rotation(rotation)
        gravity_sensor = (tcp @ self.sensor_rotation_in_tcp).T @ self.gravity_m_s2
        force = self.mass_kg * gravity_sensor
        return np.concatenate([force, np.cross(self.center_of_mass_m, force)])

    def compensate(self, raw_wrench, rotation) -> np.ndarray:
        """The contact wrench: `raw_wrench` minus bias minus the tool's weight at TCP `rotation`.

        On the control path: non-finite input gives a non-finite result (the loop's admission test then
        holds), only a wrong shape raises. The rotation is trusted to be orthonormal (a rotation vector is).
        """
        raw = np.asarray(raw_wrench, dtype=np.float64)
        if raw.shape != (6,):
            raise ValueError(f"raw_wrench must have shape (6,), got {raw.shape}")
        with np.errstate(invalid="ignore", over="ignore"):
            return raw - self.bias_n_nm - self.gravity_wrench(rotation)

    def compensate_sample(self, sample: WrenchSample, rotation) -> WrenchSample:
        """`compensate` on a sample; stamp and sequence are kept (the age of the data does not change)."""
        return WrenchSample(self.compensate(sample.wrench, rotation), sample.stamp_s, sample.sequence)

    def to_dict(self) -> dict:
        return {
            "format": FILE_FORMAT, "version": FILE_VERSION,
            "bias_n_nm": self.bias_n_nm.tolist(), "mass_kg": float(self.mass_kg),
            "center_of_mass_m": self.center_of_mass_m.tolist(), "gravity_m_s2": self.gravity_m_s2.tolist(),
            "sensor_rotation_in_tcp": self.sensor_rotation_in_tcp.tolist(), "pose_count": int(self.pose_count),
            "condition_number": float(self.condition_number),
            "residual_force_rms_n": float(self.residual_force_rms_n),
            "residual_torque_rms_nm": float(self.residual_torque_rms_nm),
        }

    @classmethod
    def from_dict(cls, fields: dict, source: str = "calibration") -> "Calibration":
        """Rebuild from `to_dict`'s output, checking every field; `source` names the origin in errors."""
        if not isinstance(fields, dict):
            raise ValueError(f"{source}: expected a JSON object, got {type(fields).__name__}")
        expected = set(FIELD_NAMES)
        missing, unknown = sorted(expected - set(fields)), sorted(set(fields) - expected)
        if missing or unknown:
            raise ValueError(f"{source}: missing field(s) {missing}, unknown field(s) {unknown}")
        if fields["format"] != FILE_FORMAT or fields["version"] != FILE_VERSION:
            raise ValueError(f"{source}: format/version must be {FILE_FORMAT!r}/{FILE_VERSION}, got "
                             f"{fields['format']!r}/{fields['version']!r}")
        pose_count = fields["pose_count"]
        if not (isinstance(pose_count, int) and not isinstance(pose_count, bool) and pose_count >= MIN_POSES):
            raise ValueError(f"{source}: pose_count must be an int >= {MIN_POSES}, got {pose_count!r}")
        mount = _field_array(fields, "sensor_rotation_in_tcp", (3, 3), source)
        as_rotation_matrices(mount[None], f"{source}: sensor_rotation_in_tcp")
        gravity = _field_array(fields, "gravity_m_s2", (3,), source)
        if not np.linalg.norm(gravity) > 0:
            raise ValueError(f"{source}: gravity_m_s2 must be a non-zero vector, got {gravity.tolist()}")
        center = _field_array(fields, "center_of_mass_m", (3,), source)
        if np.linalg.norm(center) > MAX_CENTER_OF_MASS_M:
            raise ValueError(f"{source}: center_of_mass_m {center.tolist()} is farther than "
                             f"{MAX_CENTER_OF_MASS_M} m from the sensor")
        condition = _field_float(fields, "condition_number", source, minimum=1.0)
        return cls(bias_n_nm=_field_array(fields, "bias_n_nm", (6,), source),
                   mass_kg=_field_float(fields, "mass_kg", source), center_of_mass_m=center,
                   gravity_m_s2=gravity, sensor_rotation_in_tcp=mount, pose_count=pose_count,
                   condition_number=condition,
                   residual_force_rms_n=_field_float(fields, "residual_force_rms_n", source, minimum=0.0),
                   residual_torque_rms_nm=_field_float(fields, "residual_torque_rms_nm", source, minimum=0.0))

    def save(self, path) -> None:
        """Write JSON atomically (a temporary file renamed over `path`): a crash leaves the old file or the
        new one, never half of one."""
        path = os.fspath(path)
        directory = os.path.dirname(os.path.abspath(path))
        handle, temporary = tempfile.mkstemp(prefix=".calibration-", suffix=".json", dir=directory)
        try:
            with os.fdopen(handle, "w") as stream:
                json.dump(self.to_dict(), stream, indent=2)
                stream.write("\n")
                stream.flush()
                os.fsync(stream.fileno())
            os.replace(temporary, path)
        except BaseException:
            os.unlink(temporary)
            raise

    @classmethod
    def load(cls, path) -> "Calibration":
        """Read a file written by `save`; any missing, malformed, non-finite or out-of-range field raises
        `ValueError` naming the file and the field."""
        path = os.fspath(path)
        with open(path) as stream:
            try:
                fields = json.load(stream)
            except json.JSONDecodeError as error:
                raise ValueError(f"{path}: not valid JSON ({error})") from None
        return cls.from_dict(fields, source=path)


def _field_array(fields: dict, name: str, shape: tuple, source: str) -> np.ndarray:
    try:
        value = np.array(fields[name], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: {name} must be numbers of shape {shape}, got {fields[name]!r}") from None
    if value.shape != shape:
        raise ValueError(f"{source}: {name} must have shape {shape}, got {value.shape}")
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{source}: {name} must be finite, got {value.tolist()}")
    return value


def _field_float(fields: dict, name: str, source: str, minimum: Optional[float] = None) -> float:
    value = fields[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{source}: {name} must be a finite number, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{source}: {name} must be >= {minimum}, got {value}")
    return float(value)


def _one_rotation(rotation) -> np.ndarray:
    rotation = np.asarray(rotation, dtype=np.float64)
    if rotation.shape == (3,):
        return rotvec_to_matrix(rotation)
    if rotation.shape == (3, 3):
        return rotation
    raise ValueError(f"rotation must be a (3,) rotation vector or a (3, 3) matrix, got {rotation.shape}")


def calibrate(rotations, wrenches, *, gravity_m_s2=STANDARD_GRAVITY_M_S2, sensor_rotation_in_tcp=None,
              max_condition: float = DEFAULT_MAX_CONDITION) -> Calibration:
    """Fit bias, tool mass and centre of mass to raw static wrenches (N, 6) at TCP `rotations`.

    `rotations`: (N, 3) TCP rotation vectors [rad] or (N, 3, 3) matrices, base frame. Each wrench should be
    an average over a still second or so in that pose. Raises `ValueError` for fewer than 3 poses, poses
    whose gravity directions do not pin the ten unknowns (condition number above `max_condition`),
    non-finite data, or a fit that puts the centre of mass implausibly far (> 1 m) from the sensor.
    """
    matrices = as_rotation_matrices(rotations)
    wrenches = np.asarray(wrenches, dtype=np.float64)
    if wrenches.shape != (len(matrices), 6):
        raise ValueError(f"wrenches must have shape ({len(matrices)}, 6) to match rotations, got {wrenches.shape}")
    if not np.all(np.isfinite(wrenches)):
        raise ValueError(f"wrenches[{_first_bad_row(wrenches)}] is not finite")
    if len(matrices) < MIN_POSES:
        raise ValueError(f"calibrate needs at least {MIN_POSES} static poses, got {len(matrices)}")
    gravity = np.asarray(gravity_m_s2, dtype=np.float64)
    if gravity.shape != (3,) or not np.all(np.isfinite(gravity)) or not np.linalg.norm(gravity) > 0:
        raise ValueError(f"gravity_m_s2 must be a finite non-zero (3,) vector, got {gravity_m_s2!r}")
    mount = np.eye(3) if sensor_rotation_in_tcp is None else as_rotation_matrices(
        np.asarray(sensor_rotation_in_tcp, dtype=np.float64)[None], "sensor_rotation_in_tcp")[0]

    design = design_matrix(_gravity_in_sensor(matrices, gravity, mount))
    condition = equilibrated_condition(design)
    if not condition <= max_condition:
        raise ValueError(f"static poses too similar: condition number {condition:.3g} exceeds max_condition "
                         f"{max_condition:g}; tilt the tool about two different axes (>= ~30 deg)")
    solution, *_ = np.linalg.lstsq(design, wrenches.reshape(-1), rcond=None)
    bias, mass, first_moment = solution[:6], float(solution[6]), solution[7:10]
    with np.errstate(divide="ignore", invalid="ignore"):
        center = first_moment / mass
    if not (np.all(np.isfinite(center)) and np.linalg.norm(center) <= MAX_CENTER_OF_MASS_M):
        raise ValueError(f"fit puts the centre of mass at {center.tolist()} m (mass {mass:.4g} kg), beyond "
                         f"{MAX_CENTER_OF_MASS_M} m: the poses and wrenches do not match a rigid tool")
    residual = (wrenches.reshape(-1) - design @ solution).reshape(-1, 6)
    return Calibration(bias_n_nm=bias, mass_kg=mass, center_of_mass_m=center, gravity_m_s2=gravity,
                       sensor_rotation_in_tcp=mount, pose_count=len(matrices), condition_number=condition,
                       residual_force_rms_n=float(np.sqrt(np.mean(residual[:, :3] ** 2))),
                       residual_torque_rms_nm=float(np.sqrt(np.mean(residual[:, 3:] ** 2))))
