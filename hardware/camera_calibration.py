"""Where the cameras are: the wrist camera's hand-eye transform and the external camera's pose in the robot
base frame, from a few views of a printed ChArUco target, with OpenCV's calibration routines.

Owns the target (`CalibrationTarget`: a ChArUco board, its detection and PnP pose, `TargetView`), the two
solvers (`calibrate_wrist_camera`: `cv2.calibrateHandEye`, camera on the tool, target fixed in the cell;
`calibrate_external_camera`: `cv2.calibrateRobotWorldHandEye`, camera fixed, target on the tool), the result
(`CameraCalibration`: JSON save/load with every field validated, and `QualityLimits`: a poor calibration is
never saved), a renderer of the target seen from a known pose (`render_target`, for the synthetic tests and
`camera_cli selftest`) and the capture set on disk (`save_capture`, `load_capture`). No JAX; no robot I/O
(poses come in as numbers; `hardware.camera_cli` wires a robot and a camera to it).

Frames and conventions: poses are 4x4 homogeneous transforms `T_a_b` (frame b in frame a) or the robot's
(x, y, z, rx, ry, rz) in m and rad (rotation vector), TCP in the base frame (`hardware.interfaces`). The
camera frame is the colour optical frame (x right, y down, z forward); the target frame has its origin at
the board's top-left outer corner, x along the squares' columns, y along its rows (down the printed page),
z into the board.

The wrist camera (eye in hand): for every view i, T_base_target = T_base_tool_i X T_cam_target_i with
X = T_tool_cam unknown and T_base_target fixed; `cv2.calibrateHandEye` solves A X = X B from the tool
poses and the PnP poses; every method of OpenCV is run and the one whose target pose is most consistent
across views is kept. The external camera (eye to hand), target on the tool: T_cam_target_i =
T_cam_base T_base_tool_i T_tool_target; written as inv(T_cam_target_i) T_cam_base = T_target_tool
inv(T_base_tool_i), this is OpenCV's robot-world/hand-eye form A_i X = Z B_i (its "world" is our camera,
its "camera" our target), solved by `cv2.calibrateRobotWorldHandEye` for T_cam_base and T_target_tool.
(A joint refinement of both transforms on the corners' reprojection was tried and dropped: with the robot's
own pose noise in the chain, the reprojection optimum moved the wrist camera 1 mm and 0.5 deg away from
the truth on the synthetic cell, where the closed forms, which solve rotation and translation in pose
space, stay within 0.1 mm and 0.05 deg.)

Quality, the same three measures for both (stored in the file, checked against `QualityLimits` by `save`
and `load`):

* `residual_translation_rms_m`, `residual_rotation_rms_deg`: the target's pose in the base frame computed
  two ways per view (through the camera and through the robot) disagrees by this much, RMS over views;
* `reprojection_rms_px`: the target's corners projected through the whole calibrated chain (robot pose,
  calibration, intrinsics) against the detected corners, RMS over all corners of all views;
* `rotation_spread_deg`, `axis_ratio`: how far apart the tool orientations are (largest relative rotation)
  and whether the relative rotations turn about at least two different axes (the second singular value of
  their angle-weighted axes over the first). Rotations about a single axis leave the hand-eye translation
  along that axis undetermined, so `calibrate_*` refuses such a set outright, as `hardware.calibration`
  refuses static poses that do not pin its unknowns.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np

from hardware.cameras import Intrinsics, RigidTransform

FILE_FORMAT = "paco-jax/camera-calibration"
FILE_VERSION = 1
MIN_VIEWS = 3  # OpenCV's minimum; QualityLimits asks for more
MIN_CORNERS = 6  # ChArUco corners in one view for a PnP pose
CAMERA_FRAME = "camera_color_optical"
CAPTURE_FILE = "capture.json"
_HAND_EYE_METHODS = ("TSAI", "PARK", "HORAUD", "ANDREFF", "DANIILIDIS")
_ROBOT_WORLD_METHODS = ("SHAH", "LI")


def _cv2():
    import cv2

    return cv2


# ------------------------------------------------------------------------------------------ poses

def pose_to_matrix(pose) -> np.ndarray:
    """(6,) x, y, z [m], rotation vector [rad] -> (4, 4); a (4, 4) passes through (checked)."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape == (4, 4):
        return RigidTransform.from_matrix(pose, "a", "b").matrix
    if pose.shape != (6,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"a pose is 6 finite numbers (x, y, z, rx, ry, rz) or a (4, 4) matrix, got {pose!r}")
    out = np.eye(4)
    out[:3, :3] = _cv2().Rodrigues(pose[3:])[0]
    out[:3, 3] = pose[:3]
    return out


def matrix_to_pose(matrix) -> np.ndarray:
    matrix = np.asarray(matrix, dtype=np.float64)
    return np.concatenate([matrix[:3, 3], _cv2().Rodrigues(matrix[:3, :3])[0].ravel()])


def _inverse(matrix: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = matrix[:3, :3].T
    out[:3, 3] = -matrix[:3, :3].T @ matrix[:3, 3]
    return out


def _from_rt(rotation, translation) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    out[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return out


def rotation_angle_deg(rotation: np.ndarray) -> float:
    cosine = (np.trace(rotation) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, cosine))))


def _mean_rotation(rotations: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius) to the mean of `rotations` (chordal L2 mean)."""
    u, _s, vt = np.linalg.svd(np.mean(rotations, axis=0))
    mean = u @ vt
    if np.linalg.det(mean) < 0:
        u[:, -1] *= -1
        mean = u @ vt
    return mean


def motion_diversity(tool_matrices: Sequence[np.ndarray]) -> tuple:
    """(largest relative rotation between two tool poses [deg], axis ratio) of a pose set (see the module
    docstring): the axes of every pairwise relative rotation, weighted by its angle, stacked; the ratio of
    the second to the first singular value is ~0 for rotations about one axis, up to 1 for varied ones."""
    axes, largest = [], 0.0
    cv2 = _cv2()
    for i in range(len(tool_matrices)):
        for j in range(i + 1, len(tool_matrices)):
            relative = tool_matrices[i][:3, :3].T @ tool_matrices[j][:3, :3]
            rotvec = cv2.Rodrigues(relative)[0].ravel()
            angle = float(np.linalg.norm(rotvec))
            largest = max(largest, math.degrees(angle))
            if angle > 1e-9:
                axes.append(rotvec)  # angle-weighted axis
    if len(axes) < 2:
        return largest, 0.0
    singular = np.linalg.svd(np.asarray(axes), compute_uv=False)
    return largest, float(singular[1] / singular[0]) if singular[0] > 0 else 0.0


# ------------------------------------------------------------------------------------------ the target

@dataclasses.dataclass(frozen=True)
class TargetView:
    """One detection of the target: its corners in the image and its PnP pose in the camera frame."""

    ids: np.ndarray  # (N,) ChArUco corner ids
    image_points: np.ndarray  # (N, 2) px
    object_points: np.ndarray  # (N, 3) m, target frame
    T_cam_target: np.ndarray  # (4, 4)
    reprojection_rms_px: float  # of this view's own PnP pose


@dataclasses.dataclass(frozen=True)
class CalibrationTarget:
    """A ChArUco board: `squares_x` by `squares_y` squares of `square_m`, ArUco markers of `marker_m` from
    `dictionary` in the white squares. Print it at scale (check the printed square with a ruler: the
    calibration is only as right as `square_m`) and mount it flat. The default is 7 x 5 squares of 30 mm:
    a 210 x 150 mm board, an A5 sheet."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.030
    marker_m: float = 0.022
    dictionary: str = "DICT_5X5_100"

    def __post_init__(self):
        for name in ("squares_x", "squares_y"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 3:
                raise ValueError(f"CalibrationTarget.{name} must be an integer >= 3, got {value!r}")
        for name in ("square_m", "marker_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"CalibrationTarget.{name} must be a finite length > 0 in m, got {value!r}")
        if not self.marker_m < self.square_m:
            raise ValueError(f"CalibrationTarget.marker_m ({self.marker_m}) must be smaller than square_m ({self.square_m})")
        if not hasattr(_cv2().aruco, self.dictionary):
            raise ValueError(f"CalibrationTarget.dictionary {self.dictionary!r} is not an OpenCV ArUco dictionary")

    def board(self):
        aruco = _cv2().aruco
        return aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m,
                                  aruco.getPredefinedDictionary(getattr(aruco, self.dictionary)))

    @property
    def corner_points(self) -> np.ndarray:
        """(N, 3) every inner corner in the target frame, indexed by ChArUco corner id."""
        return np.asarray(self.board().getChessboardCorners(), dtype=np.float64)

    def texture(self, pixels_per_square: int = 100, margin_squares: float = 0.5) -> tuple:
        """(grey image of the board with a white margin, px per m, the target origin's texture coordinate)."""
        margin = int(round(margin_squares * pixels_per_square))
        size = (self.squares_x * pixels_per_square + 2 * margin, self.squares_y * pixels_per_square + 2 * margin)
        image = self.board().generateImage(size, marginSize=margin, borderBits=1)
        return image, pixels_per_square / self.square_m, margin - 0.5

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, fields, source: str = "target") -> "CalibrationTarget":
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(fields, Mapping) or set(fields) != names:
            raise ValueError(f"{source}: target must be a JSON object with exactly {sorted(names)}, got {fields!r}")
        try:
            return cls(**fields)
        except ValueError as error:
            raise ValueError(f"{source}: {error}") from None

    def detect(self, image: np.ndarray, intrinsics: Intrinsics) -> Optional[TargetView]:
        """The target's corners and pose in one RGB (or grey) image, or None if fewer than `MIN_CORNERS`
        corners (or only collinear ones) were found."""
        cv2 = _cv2()
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
        detector = cv2.aruco.CharucoDetector(self.board())
        corners, ids, _markers, _marker_ids = detector.detectBoard(grey)
        if ids is None or len(ids) < MIN_CORNERS:
            return None
        ids = ids.ravel().astype(int)
        image_points = corners.reshape(-1, 2).astype(np.float64)
        object_points = self.corner_points[ids]
        centred = object_points[:, :2] - object_points[:, :2].mean(axis=0)
        if np.linalg.svd(centred, compute_uv=False)[1] < 0.5 * self.square_m:  # all on one line
            return None
        matrix, distortion = intrinsics.camera_matrix, intrinsics.opencv_distortion()
        ok, rvec, tvec = cv2.solvePnP(object_points, image_points, matrix, distortion, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return None
        rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, matrix, distortion, rvec, tvec)
        projected = cv2.projectPoints(object_points, rvec, tvec, matrix, distortion)[0].reshape(-1, 2)
        rms = float(np.sqrt(np.mean(np.sum((projected - image_points) ** 2, axis=1))))
        return TargetView(ids=ids, image_points=image_points, object_points=object_points,
                          T_cam_target=_from_rt(cv2.Rodrigues(rvec)[0], tvec), reprojection_rms_px=rms)


def render_target(target: CalibrationTarget, intrinsics: Intrinsics, T_cam_target: np.ndarray, *,
                  rng: Optional[np.random.Generator] = None, noise_std: float = 2.0, blur_sigma_px: float = 0.7,
                  background: int = 90, pixels_per_square: int = 60) -> np.ndarray:
    """An RGB image of the target seen from `T_cam_target` through an undistorted pinhole with
    `intrinsics`: the board's texture warped by the plane's homography K [r1 r2 t] S (S: texture pixel ->
    target metres), on a grey background, blurred by `blur_sigma_px` and with Gaussian pixel noise of
    `noise_std` grey levels (for the synthetic tests and the self-check)."""
    cv2 = _cv2()
    if intrinsics.distorted:
        raise ValueError("render_target draws through an undistorted pinhole; pass intrinsics without distortion")
    texture, px_per_m, origin = target.texture(pixels_per_square)
    texture = cv2.GaussianBlur(texture, (0, 0), 0.5)  # against aliasing when the board is small in the image
    to_metres = np.array([[1 / px_per_m, 0, -origin / px_per_m], [0, 1 / px_per_m, -origin / px_per_m], [0, 0, 1]])
    pose = np.asarray(T_cam_target, dtype=np.float64)
    plane = np.column_stack([pose[:3, 0], pose[:3, 1], pose[:3, 3]])
    homography = intrinsics.camera_matrix @ plane @ to_metres
    size = (intrinsics.width, intrinsics.height)
    warped = cv2.warpPerspective(texture.astype(np.float32), homography, size, flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    image = np.where(warped < 0, float(background), warped)
    if blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px)
    if noise_std > 0:
        image = image + (rng or np.random.default_rng(0)).normal(0.0, noise_std, image.shape)
    grey = np.clip(np.round(image), 0, 255).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=2)


# ------------------------------------------------------------------------------------------ quality

@dataclasses.dataclass(frozen=True)
class QualityLimits:
    """What a calibration must meet to be saved. The defaults suit a D400 at 0.3-1 m from a 30 mm-square
    board and an arm repeatable to ~0.05 mm: a good set gives well under a third of each."""

    min_views: int = 6
    min_rotation_spread_deg: float = 20.0
    min_axis_ratio: float = 0.15
    max_residual_translation_rms_m: float = 0.002
    max_residual_rotation_rms_deg: float = 0.5
    max_reprojection_rms_px: float = 2.0

    def __post_init__(self):
        if isinstance(self.min_views, bool) or not isinstance(self.min_views, int) or self.min_views < MIN_VIEWS:
            raise ValueError(f"QualityLimits.min_views must be an integer >= {MIN_VIEWS}, got {self.min_views!r}")
        for field in dataclasses.fields(self):
            if field.name == "min_views":
                continue
            value = getattr(self, field.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
                raise ValueError(f"QualityLimits.{field.name} must be a finite number > 0, got {value!r}")


# Per role: on the synthetic cell (10 seeds), 12 views put the wrist camera within 0.4 mm and 0.06 deg; the
# external camera needed 20 views to stay within 1.6 mm and 0.15 deg (12 gave up to 3.7 mm), and its
# consistency residual does not reveal that error, so the view count is the guard.
DEFAULT_LIMITS = {"wrist": QualityLimits(min_views=8), "external": QualityLimits(min_views=15)}

# The external camera is 0.6-1 m from the work area: a board of 30 mm squares is then ~23 px a square and its
# per-view PnP depth is off by millimetres; this A4 board (280 x 200 mm) halves that.
EXTERNAL_TARGET = CalibrationTarget(square_m=0.040, marker_m=0.030)


class PoorCalibration(ValueError):
    """A calibration that does not meet its `QualityLimits`; the message names every failing field."""


# ------------------------------------------------------------------------------------------ the result

FIELD_NAMES = ("format", "version", "role", "serial", "parent", "rotation", "translation_m", "other_rotation",
               "other_translation_m", "other_frames", "intrinsics", "target", "method", "view_count",
               "rotation_spread_deg", "axis_ratio", "residual_translation_rms_m", "residual_rotation_rms_deg",
               "reprojection_rms_px", "quality_limits")


@dataclasses.dataclass(frozen=True, eq=False)
class CameraCalibration:
    """A fitted camera pose: `rotation`, `translation_m` place the camera optical frame in `parent` ("tool"
    for the wrist camera, "base" for the external one). `other_*` is the by-product the fit also yields (the
    target in the base frame for the wrist camera; the target on the tool for the external one), named by
    `other_frames` ([parent, child])."""

    role: str
    serial: str
    parent: str
    rotation: np.ndarray
    translation_m: np.ndarray
    other_rotation: np.ndarray
    other_translation_m: np.ndarray
    other_frames: tuple
    intrinsics: Intrinsics
    target: CalibrationTarget
    method: str
    view_count: int
    rotation_spread_deg: float
    axis_ratio: float
    residual_translation_rms_m: float
    residual_rotation_rms_deg: float
    reprojection_rms_px: float
    quality_limits: QualityLimits = QualityLimits()

    def __post_init__(self):
        expected = {"wrist": "tool", "external": "base"}
        if self.role not in expected:
            raise ValueError(f"CameraCalibration.role must be 'wrist' or 'external', got {self.role!r}")
        if self.parent != expected[self.role]:
            raise ValueError(f"CameraCalibration.parent of the {self.role} camera must be {expected[self.role]!r}, "
                             f"got {self.parent!r}")
        for name in ("rotation", "other_rotation"):
            object.__setattr__(self, name, RigidTransform(getattr(self, name), np.zeros(3), "a", "b").rotation)
        for name in ("translation_m", "other_translation_m"):
            object.__setattr__(self, name, RigidTransform(np.eye(3), getattr(self, name), "a", "b").translation_m)

    @property
    def extrinsics(self) -> RigidTransform:
        """The camera in its parent frame, for `hardware.cameras.CameraInfo.extrinsics`."""
        return RigidTransform(self.rotation, self.translation_m, self.parent, CAMERA_FRAME)

    @property
    def matrix(self) -> np.ndarray:
        return _from_rt(self.rotation, self.translation_m)

    def failures(self, limits: Optional[QualityLimits] = None) -> list:
        """'field value vs limit' for every quality measure outside `limits` (default: its own)."""
        limits = limits or self.quality_limits
        checks = (("view_count", self.view_count, ">=", limits.min_views),
                  ("rotation_spread_deg", self.rotation_spread_deg, ">=", limits.min_rotation_spread_deg),
                  ("axis_ratio", self.axis_ratio, ">=", limits.min_axis_ratio),
                  ("residual_translation_rms_m", self.residual_translation_rms_m, "<=",
                   limits.max_residual_translation_rms_m),
                  ("residual_rotation_rms_deg", self.residual_rotation_rms_deg, "<=", limits.max_residual_rotation_rms_deg),
                  ("reprojection_rms_px", self.reprojection_rms_px, "<=", limits.max_reprojection_rms_px))
        out = []
        for name, value, sense, limit in checks:
            good = value >= limit if sense == ">=" else value <= limit
            if not (math.isfinite(value) and good):
                out.append(f"{name} {value:.4g} (limit {sense} {limit:g})")
        return out

    def to_dict(self) -> dict:
        return {"format": FILE_FORMAT, "version": FILE_VERSION, "role": self.role, "serial": self.serial,
                "parent": self.parent, "rotation": self.rotation.tolist(), "translation_m": self.translation_m.tolist(),
                "other_rotation": self.other_rotation.tolist(), "other_translation_m": self.other_translation_m.tolist(),
                "other_frames": list(self.other_frames), "intrinsics": self.intrinsics.to_dict(),
                "target": self.target.to_dict(), "method": self.method, "view_count": self.view_count,
                "rotation_spread_deg": self.rotation_spread_deg, "axis_ratio": self.axis_ratio,
                "residual_translation_rms_m": self.residual_translation_rms_m,
                "residual_rotation_rms_deg": self.residual_rotation_rms_deg,
                "reprojection_rms_px": self.reprojection_rms_px,
                "quality_limits": dataclasses.asdict(self.quality_limits)}

    @classmethod
    def from_dict(cls, fields, source: str = "camera calibration") -> "CameraCalibration":
        """Rebuild from `to_dict`'s output, checking every field and the quality against the stored limits."""
        if not isinstance(fields, dict):
            raise ValueError(f"{source}: expected a JSON object, got {type(fields).__name__}")
        missing, unknown = sorted(set(FIELD_NAMES) - set(fields)), sorted(set(fields) - set(FIELD_NAMES))
        if missing or unknown:
            raise ValueError(f"{source}: missing field(s) {missing}, unknown field(s) {unknown}")
        if fields["format"] != FILE_FORMAT or fields["version"] != FILE_VERSION:
            raise ValueError(f"{source}: format/version must be {FILE_FORMAT!r}/{FILE_VERSION}, got "
                             f"{fields['format']!r}/{fields['version']!r}")
        for name in ("role", "serial", "parent", "method"):
            if not isinstance(fields[name], str):
                raise ValueError(f"{source}: {name} must be a string, got {fields[name]!r}")
        count = fields["view_count"]
        if isinstance(count, bool) or not isinstance(count, int) or count < MIN_VIEWS:
            raise ValueError(f"{source}: view_count must be an integer >= {MIN_VIEWS}, got {count!r}")
        numbers = {}
        for name in ("rotation_spread_deg", "axis_ratio", "residual_translation_rms_m", "residual_rotation_rms_deg",
                     "reprojection_rms_px"):
            value = fields[name]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
                raise ValueError(f"{source}: {name} must be a finite number >= 0, got {value!r}")
            numbers[name] = float(value)
        frames = fields["other_frames"]
        if not (isinstance(frames, list) and len(frames) == 2 and all(isinstance(f, str) and f for f in frames)):
            raise ValueError(f"{source}: other_frames must be two frame names, got {frames!r}")
        if not isinstance(fields["quality_limits"], dict):
            raise ValueError(f"{source}: quality_limits must be a JSON object, got {fields['quality_limits']!r}")
        try:
            limits = QualityLimits(**fields["quality_limits"])
            arrays = {name: np.asarray(fields[name], dtype=np.float64)
                      for name in ("rotation", "translation_m", "other_rotation", "other_translation_m")}
            calibration = cls(role=fields["role"], serial=fields["serial"], parent=fields["parent"], **arrays,
                              other_frames=tuple(frames), intrinsics=Intrinsics.from_dict(fields["intrinsics"], source),
                              target=CalibrationTarget.from_dict(fields["target"], source), method=fields["method"],
                              view_count=count, quality_limits=limits, **numbers)
        except (TypeError, ValueError) as error:
            raise ValueError(f"{source}: {error}") from None
        failures = calibration.failures()
        if failures:
            raise PoorCalibration(f"{source}: the calibration does not meet its quality limits: {'; '.join(failures)}")
        return calibration

    def save(self, path) -> None:
        """Write JSON atomically, only if the calibration meets its `quality_limits` (stored with it; use
        `dataclasses.replace` for others). Raises PoorCalibration naming each failing measure, its value and
        its limit, and writes nothing."""
        failures = self.failures()
        if failures:
            raise PoorCalibration(f"refusing to save a poor {self.role} camera calibration: {'; '.join(failures)}")
        path = os.fspath(path)
        directory = os.path.dirname(os.path.abspath(path))
        handle, temporary = tempfile.mkstemp(prefix=".camera-calibration-", suffix=".json", dir=directory)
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
    def load(cls, path) -> "CameraCalibration":
        path = os.fspath(path)
        with open(path) as stream:
            try:
                fields = json.load(stream)
            except json.JSONDecodeError as error:
                raise ValueError(f"{path}: not valid JSON ({error})") from None
        return cls.from_dict(fields, source=path)


# ------------------------------------------------------------------------------------------ the solvers

def _check_inputs(tool_poses, views, intrinsics: Intrinsics) -> list:
    tools = [pose_to_matrix(pose) for pose in tool_poses]
    if len(tools) != len(views):
        raise ValueError(f"{len(tools)} tool poses for {len(views)} target views: one pose per view")
    missing = [i for i, view in enumerate(views) if view is None]
    if missing:
        raise ValueError(f"the target was not found in view(s) {missing}: drop them (and their poses) or recapture")
    if len(tools) < MIN_VIEWS:
        raise ValueError(f"a camera calibration needs at least {MIN_VIEWS} views, got {len(tools)}")
    spread, ratio = motion_diversity(tools)
    if spread < 5.0 or ratio < 0.02:
        raise ValueError(f"the tool orientations barely differ (largest relative rotation {spread:.1f} deg, axis ratio "
                         f"{ratio:.3f}): rotate the tool about at least two different axes by >= 20 deg")
    return tools


def _chain_reprojection(views, predicted_T_cam_target, intrinsics: Intrinsics) -> float:
    cv2 = _cv2()
    squared, count = 0.0, 0
    for view, pose in zip(views, predicted_T_cam_target):
        rvec = cv2.Rodrigues(pose[:3, :3])[0]
        projected = cv2.projectPoints(view.object_points, rvec, pose[:3, 3], intrinsics.camera_matrix,
                                      intrinsics.opencv_distortion())[0].reshape(-1, 2)
        squared += float(np.sum((projected - view.image_points) ** 2))
        count += len(projected)
    return math.sqrt(squared / count)


def _spread(a: np.ndarray, b: np.ndarray) -> tuple:
    """RMS translation [m] and rotation [deg] between per-view poses a[i] and b[i] ((N, 4, 4) each)."""
    translation = np.linalg.norm(a[:, :3, 3] - b[:, :3, 3], axis=1)
    rotation = [rotation_angle_deg(x[:3, :3].T @ y[:3, :3]) for x, y in zip(a, b)]
    return float(np.sqrt(np.mean(translation ** 2))), float(np.sqrt(np.mean(np.square(rotation))))


def calibrate_wrist_camera(tool_poses, views: Sequence[Optional[TargetView]], intrinsics: Intrinsics, *,
                           target: CalibrationTarget = CalibrationTarget(), serial: str = "",
                           limits: QualityLimits = DEFAULT_LIMITS["wrist"]) -> CameraCalibration:
    """The wrist camera in the tool (TCP) frame from the TCP poses (base frame) at which the fixed target was
    seen, one per view. Raises ValueError for too few views, a missing detection or orientations that do not
    pin the solution; a poor but solvable set is returned with its measures (`save` refuses it)."""
    cv2 = _cv2()
    tools = _check_inputs(tool_poses, views, intrinsics)
    seen = [view.T_cam_target for view in views]
    best = None
    for name in _HAND_EYE_METHODS:
        rotation, translation = cv2.calibrateHandEye([t[:3, :3] for t in tools], [t[:3, 3:4] for t in tools],
                                                     [s[:3, :3] for s in seen], [s[:3, 3:4] for s in seen],
                                                     method=getattr(cv2, f"CALIB_HAND_EYE_{name}"))
        X = _from_rt(rotation, translation)
        if not np.all(np.isfinite(X)) or abs(np.linalg.det(X[:3, :3]) - 1) > 1e-6:
            continue
        targets = np.array([t @ X @ s for t, s in zip(tools, seen)])  # the target in the base frame, once per view
        mean = _from_rt(_mean_rotation(targets[:, :3, :3]), targets[:, :3, 3].mean(axis=0))
        residual = _spread(targets, np.repeat(mean[None], len(targets), axis=0))
        if best is None or residual[0] < best[2][0]:
            best = (name, X, residual, mean)
    if best is None:
        raise ValueError("no hand-eye method of OpenCV returned a rotation for these views")
    name, X, (translation_rms, rotation_rms), base_target = best
    predicted = [_inverse(X) @ _inverse(t) @ base_target for t in tools]
    spread, ratio = motion_diversity(tools)
    return CameraCalibration(role="wrist", serial=serial, parent="tool", rotation=X[:3, :3], translation_m=X[:3, 3],
                             other_rotation=base_target[:3, :3], other_translation_m=base_target[:3, 3],
                             other_frames=("base", "target"), intrinsics=intrinsics, target=target,
                             method=f"calibrateHandEye/{name}", view_count=len(tools), rotation_spread_deg=spread,
                             axis_ratio=ratio, residual_translation_rms_m=translation_rms,
                             residual_rotation_rms_deg=rotation_rms,
                             reprojection_rms_px=_chain_reprojection(views, predicted, intrinsics), quality_limits=limits)


def calibrate_external_camera(tool_poses, views: Sequence[Optional[TargetView]], intrinsics: Intrinsics, *,
                              target: CalibrationTarget = EXTERNAL_TARGET, serial: str = "",
                              limits: QualityLimits = DEFAULT_LIMITS["external"]) -> CameraCalibration:
    """The external camera in the base frame from the TCP poses at which the target, rigidly mounted on the
    tool, was seen; also yields the target's mount on the tool. Errors as `calibrate_wrist_camera`."""
    cv2 = _cv2()
    tools = _check_inputs(tool_poses, views, intrinsics)
    target_cam = [_inverse(view.T_cam_target) for view in views]  # OpenCV's world2cam: our camera in the target
    base_tool = [_inverse(t) for t in tools]  # OpenCV's base2gripper: the base in the tool frame
    best = None
    for name in _ROBOT_WORLD_METHODS:
        r_cam_base, t_cam_base, r_target_tool, t_target_tool = cv2.calibrateRobotWorldHandEye(
            [m[:3, :3] for m in target_cam], [m[:3, 3:4] for m in target_cam],
            [m[:3, :3] for m in base_tool], [m[:3, 3:4] for m in base_tool],
            method=getattr(cv2, f"CALIB_ROBOT_WORLD_HAND_EYE_{name}"))
        base_camera = _inverse(_from_rt(r_cam_base, t_cam_base))
        tool_target = _inverse(_from_rt(r_target_tool, t_target_tool))
        if not (np.all(np.isfinite(base_camera)) and np.all(np.isfinite(tool_target))):
            continue
        via_camera = np.array([base_camera @ view.T_cam_target for view in views])
        via_robot = np.array([t @ tool_target for t in tools])
        residual = _spread(via_camera, via_robot)
        if best is None or residual[0] < best[2][0]:
            best = (name, base_camera, residual, tool_target)
    if best is None:
        raise ValueError("no robot-world/hand-eye method of OpenCV returned a solution for these views")
    name, base_camera, (translation_rms, rotation_rms), tool_target = best
    predicted = [_inverse(base_camera) @ t @ tool_target for t in tools]
    spread, ratio = motion_diversity(tools)
    return CameraCalibration(role="external", serial=serial, parent="base", rotation=base_camera[:3, :3],
                             translation_m=base_camera[:3, 3], other_rotation=tool_target[:3, :3],
                             other_translation_m=tool_target[:3, 3], other_frames=("tool", "target"),
                             intrinsics=intrinsics, target=target, method=f"calibrateRobotWorldHandEye/{name}",
                             view_count=len(tools), rotation_spread_deg=spread, axis_ratio=ratio,
                             residual_translation_rms_m=translation_rms, residual_rotation_rms_deg=rotation_rms,
                             reprojection_rms_px=_chain_reprojection(views, predicted, intrinsics), quality_limits=limits)


# ------------------------------------------------------------------------------------------ capture sets

def save_capture(folder, images: Sequence[np.ndarray], tool_poses, intrinsics: Intrinsics, *, role: str,
                 serial: str = "", target: CalibrationTarget = CalibrationTarget()) -> Path:
    """Write a capture set: `view-NNN.png` per image (RGB) and `capture.json` (role, serial, intrinsics,
    target, the TCP pose of every view). Returns the JSON's path."""
    cv2 = _cv2()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    poses = [matrix_to_pose(pose_to_matrix(p)).tolist() for p in tool_poses]
    if len(poses) != len(images):
        raise ValueError(f"{len(poses)} tool poses for {len(images)} images")
    names = []
    for index, image in enumerate(images):
        name = f"view-{index:03d}.png"
        if not cv2.imwrite(str(folder / name), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise OSError(f"could not write {folder / name}")
        names.append(name)
    path = folder / CAPTURE_FILE
    path.write_text(json.dumps({"role": role, "serial": serial, "intrinsics": intrinsics.to_dict(),
                                "target": target.to_dict(),
                                "views": [{"image": n, "tool_pose": p} for n, p in zip(names, poses)]}, indent=2))
    return path


def load_capture(folder) -> dict:
    """Read a capture set: role, serial, intrinsics, target, images (RGB) and tool poses; every field checked
    (errors name the file and the view)."""
    cv2 = _cv2()
    folder = Path(folder)
    path = folder / CAPTURE_FILE
    try:
        fields = json.loads(path.read_text())
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: cannot read the capture set ({error})") from None
    for key in ("role", "serial", "intrinsics", "target", "views"):
        if key not in fields:
            raise ValueError(f"{path}: missing field {key!r}")
    if fields["role"] not in ("wrist", "external"):
        raise ValueError(f"{path}: role must be 'wrist' or 'external', got {fields['role']!r}")
    images, poses = [], []
    for index, view in enumerate(fields["views"]):
        try:
            poses.append(pose_to_matrix(view["tool_pose"]))
            image = cv2.imread(str(folder / view["image"]), cv2.IMREAD_COLOR)
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"{path}: views[{index}]: {error}") from None
        if image is None:
            raise ValueError(f"{path}: views[{index}]: cannot read image {folder / view['image']}")
        images.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    return {"role": fields["role"], "serial": str(fields["serial"]),
            "intrinsics": Intrinsics.from_dict(fields["intrinsics"], str(path)),
            "target": CalibrationTarget.from_dict(fields["target"], str(path)), "images": images, "tool_poses": poses}


def calibrate_capture(folder, limits: Optional[QualityLimits] = None) -> tuple:
    """Detect the target in every image of a capture set and calibrate its camera; returns
    (CameraCalibration, indices of the views where no target was found, which are left out)."""
    capture = load_capture(folder)
    views = [capture["target"].detect(image, capture["intrinsics"]) for image in capture["images"]]
    kept = [i for i, view in enumerate(views) if view is not None]
    skipped = [i for i, view in enumerate(views) if view is None]
    solve = calibrate_wrist_camera if capture["role"] == "wrist" else calibrate_external_camera
    calibration = solve([capture["tool_poses"][i] for i in kept], [views[i] for i in kept], capture["intrinsics"],
                        target=capture["target"], serial=capture["serial"],
                        limits=limits or DEFAULT_LIMITS[capture["role"]])
    return calibration, skipped


# ------------------------------------------------------------------------------------------ a synthetic cell

def look_at(position, toward, roll_rad: float = 0.0) -> np.ndarray:
    """(4, 4) pose at `position` whose z axis points at `toward`, turned `roll_rad` about that axis (x as
    close to the base's -y as the view allows before the roll: image right for a camera looking down)."""
    position, toward = np.asarray(position, float), np.asarray(toward, float)
    z = (toward - position) / np.linalg.norm(toward - position)
    helper = np.array([0.0, -1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = helper - np.dot(helper, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    roll = _cv2().Rodrigues(z * roll_rad)[0]
    return _from_rt(roll @ np.column_stack([x, y, z]), position)


def _noisy(pose: np.ndarray, rng, translation_m: float, rotation_deg: float) -> np.ndarray:
    turn = _cv2().Rodrigues(rng.normal(0.0, math.radians(rotation_deg), 3))[0]
    return _from_rt(turn @ pose[:3, :3], pose[:3, 3] + rng.normal(0.0, translation_m, 3))


def synthetic_capture(role: str, *, views: int = 12, seed: int = 0, intrinsics: Optional[Intrinsics] = None,
                      target: Optional[CalibrationTarget] = None, pose_noise_m: float = 1e-4,
                      pose_noise_deg: float = 0.02, image_noise: float = 2.0, tilt_deg: float = 30.0) -> dict:
    """A calibration capture of a made-up cell with known answers, for the tests and the self-check.

    Wrist: the camera sits on the tool at a known `truth` = T_tool_cam and looks, from 0.30-0.45 m and up
    to `tilt_deg` off vertical, at a target lying on the table. External: a camera fixed at a known
    `truth` = T_base_cam 0.8 m from the work area looks at a target mounted 8 cm from the TCP, which the
    tool turns by up to `tilt_deg` about two axes. The target defaults to the role's (`EXTERNAL_TARGET` for the
    external camera). Images are `render_target`s with `image_noise`; the
    recorded TCP poses carry robot noise (`pose_noise_m`, `pose_noise_deg` per axis, 1 sigma)."""
    if role not in ("wrist", "external"):
        raise ValueError(f"synthetic_capture: role must be 'wrist' or 'external', got {role!r}")
    rng = np.random.default_rng(seed)
    intrinsics = intrinsics or Intrinsics(640, 480, 615.0, 615.0, 319.5, 239.5)
    target = target or (CalibrationTarget() if role == "wrist" else EXTERNAL_TARGET)
    centre = np.array([target.squares_x, target.squares_y, 0.0]) * target.square_m / 2
    if role == "wrist":
        truth = _from_rt(_cv2().Rodrigues(np.array([0.04, -0.03, math.pi / 2]))[0], [0.032, -0.058, 0.041])
        base_target = _from_rt(np.diag([1.0, -1.0, -1.0]), [0.45, 0.05, 0.02])  # flat on the table, face up
        middle = (base_target @ np.append(centre, 1.0))[:3]
        other = base_target
    else:
        truth = look_at([1.05, 0.55, 0.55], [0.45, 0.0, 0.18], roll_rad=0.2)
        other = _from_rt(_cv2().Rodrigues(np.array([0.0, math.pi / 2, 0.0]))[0], [0.0, 0.0, 0.08])  # T_tool_target
    tool_poses, images, seen = [], [], []
    attempts = 0
    while len(images) < views:
        attempts += 1
        if attempts > 50 * views:
            raise RuntimeError("synthetic_capture: could not place the views inside the image")
        tilt, azimuth = math.radians(tilt_deg) * math.sqrt(rng.uniform(0.05, 1.0)), rng.uniform(0, 2 * math.pi)
        roll = rng.uniform(-0.7, 0.7)
        if role == "wrist":
            direction = np.array([math.sin(tilt) * math.cos(azimuth), math.sin(tilt) * math.sin(azimuth), math.cos(tilt)])
            camera = look_at(middle + rng.uniform(0.30, 0.45) * direction, middle + rng.normal(0, 0.01, 3), roll)
            tool = camera @ _inverse(truth)
            cam_target = _inverse(camera) @ base_target
        else:
            place = np.array([0.45, 0.0, 0.18]) + rng.uniform(-0.05, 0.05, 3)
            toward_camera = truth[:3, 3] - place
            axis = np.cross(toward_camera, [0.0, 0.0, 1.0])
            axis /= np.linalg.norm(axis)
            tilted = _cv2().Rodrigues(axis * tilt * math.cos(azimuth))[0] @ _cv2().Rodrigues(
                np.array([0.0, 0.0, 1.0]) * tilt * math.sin(azimuth))[0] @ toward_camera
            board = look_at(place, place - tilted, roll)  # the board's z points away from the camera
            board_origin = board @ _from_rt(np.eye(3), -centre)
            tool = board_origin @ _inverse(other)
            cam_target = _inverse(truth) @ board_origin
        corners = (cam_target @ np.column_stack([target.corner_points, np.ones(len(target.corner_points))]).T)[:3]
        pixels = (intrinsics.camera_matrix @ corners)[:2] / corners[2]
        if np.any(corners[2] <= 0.1) or pixels[0].min() < 20 or pixels[0].max() > intrinsics.width - 20 \
                or pixels[1].min() < 20 or pixels[1].max() > intrinsics.height - 20:
            continue
        images.append(render_target(target, intrinsics, cam_target, rng=rng, noise_std=image_noise))
        tool_poses.append(_noisy(tool, rng, pose_noise_m, pose_noise_deg))
        seen.append(cam_target)
    return {"role": role, "images": images, "tool_poses": tool_poses, "intrinsics": intrinsics, "target": target,
            "truth": truth, "other_truth": other, "true_T_cam_target": seen}


def transform_error(estimate: np.ndarray, truth: np.ndarray) -> tuple:
    """(translation error [m], rotation error [deg]) between two (4, 4) poses."""
    return (float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3])),
            rotation_angle_deg(estimate[:3, :3].T @ truth[:3, :3]))
