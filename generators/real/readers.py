"""Readers for the files of one real RGB-D frame: images, depth, intrinsics, poses.

Every reader takes the frame's name so that its ``RealDataError`` says which frame
and which file is at fault. Conventions at this boundary:

- RGB comes out (H, W, 3) uint8 in RGB order (OpenCV reads BGR; converted here).
- Depth comes out (H, W) float32 metres along the optical axis, 0 = missing. A 16-bit
  PNG is multiplied by the depth scale; ``.npy`` is metres already. NaN and inf are
  missing (0); negative values are an error (a wrong format or scale, not a hole).
- Intrinsics come out as K (3, 3) float64 in pixels, plus the image size they were
  calibrated for when the file states it.
- Poses come out as T_wc (4, 4) float64, camera (OpenCV axes) to world.
- Side files are JSON, YAML, or a pickle (``.pkl``, as M2T2 publishes ``meta_data.pkl``)
  read with ``generators.real.safe_pickle.load_restricted``: plain data and numpy arrays
  only, anything else refused.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from generators.real.errors import RealDataError
from generators.real.safe_pickle import UnsafePickleError, load_restricted

ROTATION_TOLERANCE = 1e-3
"""Largest |R^T R - I| entry accepted for a pose's rotation block."""

POSE_KEYS = ("cam_to_world", "camera_to_world", "camera_pose", "T_wc", "pose", "extrinsics")
INTRINSICS_KEYS = ("K", "intrinsics", "camera_matrix", "intrinsic_matrix", "k")
EE_POSE_KEYS = ("ee_pose", "end_effector_pose")


@dataclass
class Intrinsics:
    """K (3, 3) float64 pixels; ``size`` (width, height) the calibration is for, if stated."""

    k: np.ndarray
    size: tuple[int, int] | None = None


def read_rgb(path: Path, frame: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a PNG or JPEG; grey images are expanded to 3 channels."""
    img = _imread(path, frame, "rgb", cv2.IMREAD_COLOR)
    if img.dtype != np.uint8:
        raise RealDataError(frame, f"rgb {path.name} is {img.dtype}, expected 8-bit")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


MM_MEDIAN_M = 20.0
"""A depth whose median valid value exceeds this many "metres" is almost surely in
millimetres (a tabletop camera sees 0.3-2 m): the reader warns and names the setting."""


def read_depth(path: Path, frame: str, scale: float, npy_scale: float = 1.0) -> np.ndarray:
    """(H, W) float32 metres, 0 = missing, from a 16-bit PNG (x ``scale``) or a ``.npy``
    (x ``npy_scale``, 1.0 = metres already).

    Warns (``generators.real`` logger) when the median valid depth is above
    ``MM_MEDIAN_M``: the values are then millimetres read as metres, and every pixel
    would end up beyond the stored depth range (missing).
    """
    if path.suffix.lower() == ".npy":
        raw = _load_npy(path, frame, "depth")
        if raw.dtype.kind not in "iuf":  # a bool or text map would read as 0 / 1 m
            raise RealDataError(
                frame,
                f"depth {path.name} holds {raw.dtype} values; expected numbers (metres, or "
                "units that [generate.real] npy_depth_scale turns into metres)",
            )
        depth = raw * np.float64(npy_scale)
        setting = "[generate.real] npy_depth_scale = 0.001"
    else:
        raw = _imread(path, frame, "depth", cv2.IMREAD_UNCHANGED)
        if raw.ndim != 2 or raw.dtype != np.uint16:
            raise RealDataError(
                frame,
                f"depth {path.name} is {raw.dtype} with shape {raw.shape}; expected a "
                "single-channel 16-bit PNG (an 8-bit PNG is usually a visualisation)",
            )
        depth = raw.astype(np.float64) * scale
        setting = "[generate.real] depth_scale = 0.001"
    depth = clean_depth(depth, frame, path.name)
    median = float(np.median(depth[depth > 0]))
    if median > MM_MEDIAN_M:
        logging.getLogger("generators.real").warning(
            "frame %r: depth %s has a median of %.4g m, which looks like millimetres read "
            "as metres; set %s (for millimetres) in the config",
            frame, path.name, median, setting,
        )  # fmt: skip
    return depth


def clean_depth(depth: np.ndarray, frame: str, name: str) -> np.ndarray:
    """(H, W) float32 metres: NaN / inf -> 0 (missing); a trailing channel of 1 is squeezed.

    Raises ``RealDataError`` on negative depth, a wrong shape, or no valid pixel.
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise RealDataError(frame, f"depth {name} has shape {depth.shape}, expected (H, W)")
    finite = np.isfinite(depth)
    negative = finite & (depth < 0)
    if negative.any():
        raise RealDataError(
            frame,
            f"depth {name} has {int(negative.sum())} negative values (min {depth[negative].min():.4g}); "
            "depth must be metres >= 0 with 0 = missing: check the file's format and depth_scale",
        )
    depth = np.where(finite, depth, 0.0).astype(np.float32)
    if not (depth > 0).any():
        raise RealDataError(frame, f"depth {name} has no valid (> 0) pixel")
    return depth


def read_intrinsics(path: Path, frame: str) -> Intrinsics:
    """K from JSON / YAML: a 3x3 (or 9-list) under K / intrinsics / camera_matrix, or fx fy cx cy.

    Also reads the PhoXi ``.intr`` JSON (``_fx``, ``_fy``, ``_cx``, ``_cy``, ``_width``,
    ``_height``), ROS ``camera_info`` YAML (``camera_matrix: {data: [...]}``) and
    ``x_offset`` / ``y_offset`` for cx / cy. The calibrated size comes from width /
    height (``img_width`` ..., ``image_width`` ...) when present.
    """
    data = read_mapping(path, frame, "intrinsics")
    flat = {str(key).lstrip("_"): value for key, value in data.items()}
    if _has_any(flat, INTRINSICS_KEYS):
        k = _k_from_matrix(flat)
    else:
        k = _k_from_scalars(flat, frame, path.name)
    if k is None:
        raise RealDataError(
            frame,
            f"intrinsics {path.name} has neither a 3x3 K ({', '.join(INTRINSICS_KEYS)}) "
            "nor fx, fy, cx, cy",
        )
    if not (np.isfinite(k).all() and k[0, 0] > 0 and k[1, 1] > 0):
        raise RealDataError(
            frame, f"intrinsics {path.name} has invalid focal lengths: {k.tolist()}"
        )
    return Intrinsics(k=k, size=_size_from(flat))


def read_pose(path: Path, frame: str) -> np.ndarray:
    """T_wc (4, 4) float64 from a JSON / YAML 4x4 (bare or under a pose key), ``.npy``/``.txt``, or ``.tf``.

    The ``.tf`` format (autolab_core ``RigidTransform``): line 1 the source frame, line 2
    the target frame, line 3 the translation, lines 4-6 the rotation's rows. A
    ``camera -> world`` file is T_wc; a ``world -> camera`` file is inverted.
    """
    suffix = path.suffix.lower()
    if suffix == ".tf":
        pose = _read_tf(path, frame)
    elif suffix in (".npy", ".txt"):
        pose = _load_npy(path, frame, "pose") if suffix == ".npy" else _load_txt(path, frame)
    else:
        data = _read_any(path, frame, "pose")
        if isinstance(data, dict):
            data = next((data[key] for key in POSE_KEYS if key in data), None)
        if data is None:
            raise RealDataError(frame, f"pose {path.name} has none of the keys {POSE_KEYS}")
        pose = np.asarray(data, dtype=np.float64)
    return validate_pose(pose, frame, path.name)


HELD_KEYS = ("held", "held_ids")
"""Keys of a frame's metadata mapping that list the instance ids the robot holds."""


def read_held(path: Path, frame: str) -> tuple[int, ...]:
    """Instance ids held by the robot, from a frame's metadata mapping (JSON, YAML, pickle).

    ``held`` / ``held_ids``: a list of ids (any layout); M2T2's ``object_label``: the name
    of the object in the gripper, an id through the file's ``label_map``. Files that are
    not mappings (``.tf``, ``.npy``) hold none.
    """
    if path.suffix.lower() in (".tf", ".npy", ".txt"):
        return ()
    data = _read_any(path, frame, "metadata")
    if not isinstance(data, dict):
        return ()
    value = next((data[key] for key in HELD_KEYS if key in data), None)
    if value is not None:
        items = [value] if isinstance(value, (int, float, str)) else list(value)
        try:
            return tuple(sorted({int(v) for v in items}))
        except (TypeError, ValueError):
            raise RealDataError(
                frame, f"{path.name}: 'held' must be a list of instance ids, got {value!r}"
            ) from None
    label = data.get("object_label")
    if not label:
        return ()
    label_map = data.get("label_map") or {}
    if isinstance(label, str) and label in label_map:
        return (int(label_map[label]),)
    raise RealDataError(frame, f"{path.name}: object_label {label!r} is not a key of its label_map")


def read_ee_pose(path: Path, frame: str) -> np.ndarray | None:
    """(7,) float64 end-effector pose (xyz m + quaternion xyzw, world), or None if not in the file.

    Accepts a 4x4 matrix or a 7-vector under ``ee_pose`` / ``end_effector_pose``.
    """
    data = _read_any(path, frame, "ee pose")
    if not isinstance(data, dict):
        return None
    value = next((data[key] for key in EE_POSE_KEYS if key in data), None)
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape == (7,):
        return arr
    pose = validate_pose(arr, frame, f"{path.name} (ee pose)")
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(pose[:3, :3]).as_quat()  # scipy's order is xyzw
    return np.concatenate([pose[:3, 3], quat])


def validate_pose(pose: np.ndarray, frame: str, name: str) -> np.ndarray:
    """Check a (4, 4) rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape == (16,):
        pose = pose.reshape(4, 4)
    if pose.shape == (3, 4):
        pose = np.vstack([pose, [0.0, 0.0, 0.0, 1.0]])
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        raise RealDataError(frame, f"pose {name} is not a finite 4x4 matrix (shape {pose.shape})")
    rot = pose[:3, :3]
    if (
        np.abs(rot.T @ rot - np.eye(3)).max() > ROTATION_TOLERANCE
        or np.linalg.det(rot) < 0
        or np.abs(pose[3] - [0.0, 0.0, 0.0, 1.0]).max() > ROTATION_TOLERANCE
    ):
        raise RealDataError(
            frame, f"pose {name} is not a rigid transform (rotation not orthonormal)"
        )
    return pose


def _read_tf(path: Path, frame: str) -> np.ndarray:
    lines = [line.strip() for line in _read_text(path, frame, "pose").splitlines() if line.strip()]
    try:
        source, target = lines[0], lines[1]
        values = np.array([[float(x) for x in line.split()] for line in lines[2:6]])
    except (IndexError, ValueError) as exc:
        raise RealDataError(frame, f"pose {path.name} is not a .tf file ({exc})") from exc
    if values.shape != (4, 3):
        raise RealDataError(frame, f"pose {path.name}: expected a translation and 3 rotation rows")
    pose = np.eye(4)
    pose[:3, :3] = values[1:]
    pose[:3, 3] = values[0]
    if source == "world" and target != "world":
        pose = np.linalg.inv(pose)
    return pose


def _k_from_matrix(flat: dict) -> np.ndarray | None:
    value = next(flat[key] for key in INTRINSICS_KEYS if key in flat)
    if isinstance(value, dict):  # ROS camera_info: {rows: 3, cols: 3, data: [...]}
        value = value.get("data")
    try:
        k = np.asarray(value, dtype=np.float64).reshape(3, 3)
    except (TypeError, ValueError):
        return None
    return k


def _k_from_scalars(flat: dict, frame: str = "", name: str = "") -> np.ndarray | None:
    """K from fx, fy, cx, cy (None when a key is missing; ``RealDataError`` when one is
    present but not a number)."""
    aliases = {"fx": ("fx",), "fy": ("fy",), "cx": ("cx", "x_offset", "ppx"),
               "cy": ("cy", "y_offset", "ppy"), "skew": ("skew",)}  # fmt: skip
    values = {}
    for key, names in aliases.items():
        found = next((a for a in names if a in flat), None)
        if found is None:
            if key == "skew":
                values[key] = 0.0
                continue
            return None
        value = flat[found]
        try:  # numbers, or numbers written as text ("615.3")
            if isinstance(value, bool) or not isinstance(value, (int, float, str, np.number)):
                raise ValueError
            values[key] = float(value)
        except ValueError:
            raise RealDataError(
                frame, f"intrinsics {name}: {found} is {value!r}; expected a number (pixels)"
            ) from None
    fx, fy, cx, cy, skew = (values[k] for k in ("fx", "fy", "cx", "cy", "skew"))
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _size_from(flat: dict) -> tuple[int, int] | None:
    for w_key, h_key in (
        ("width", "height"),
        ("img_width", "img_height"),
        ("image_width", "image_height"),
    ):
        if w_key in flat and h_key in flat:
            return int(flat[w_key]), int(flat[h_key])
    return None


def _has_any(mapping: dict, keys: tuple[str, ...]) -> bool:
    return any(key in mapping and not isinstance(mapping[key], (int, float)) for key in keys)


def _imread(path: Path, frame: str, what: str, flags: int) -> np.ndarray:
    if not path.is_file():
        raise RealDataError(frame, f"{what} file {path} does not exist")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise RealDataError(
            frame, f"cannot decode {what} file {path.name} (corrupt or not an image)"
        )
    return img


def _load_npy(path: Path, frame: str, what: str) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise RealDataError(frame, f"cannot read {what} file {path.name}: {exc}") from exc


def _load_txt(path: Path, frame: str) -> np.ndarray:
    try:
        return np.loadtxt(path, dtype=np.float64)
    except ValueError as exc:
        raise RealDataError(frame, f"cannot read pose file {path.name}: {exc}") from exc


def _read_text(path: Path, frame: str, what: str) -> str:
    if not path.is_file():
        raise RealDataError(frame, f"{what} file {path} does not exist")
    return path.read_text(encoding="utf-8")


def _read_any(path: Path, frame: str, what: str) -> object:
    if path.suffix.lower() == ".pkl":
        return _read_pickle(path, frame, what)
    text = _read_text(path, frame, what)
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            return yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise RealDataError(frame, f"cannot parse {what} file {path.name}: {exc}") from exc
    try:
        return json.loads(text)
    except ValueError as exc:
        raise RealDataError(frame, f"cannot parse {what} file {path.name}: {exc}") from exc


def _read_pickle(path: Path, frame: str, what: str) -> object:
    if not path.is_file():
        raise RealDataError(frame, f"{what} file {path} does not exist")
    try:
        return load_restricted(path.read_bytes())
    except UnsafePickleError as exc:
        raise RealDataError(
            frame,
            f"refusing {what} file {path.name}: {exc} (only dicts, lists, scalars "
            "and numpy arrays are read from a pickle)",
        ) from exc


def read_mapping(path: Path, frame: str, what: str) -> dict:
    data = _read_any(path, frame, what)
    if not isinstance(data, dict):
        raise RealDataError(frame, f"{what} file {path.name} is not a mapping")
    return data
