"""What the calibration readers share: units, matrix and camera checks, building the rig."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from limbtorch.cameras import CameraRig

PathLike = str | Path


ImageSize = Sequence[int] | Sequence[Sequence[int]] | Callable[[tuple[str, ...]], Any] | None


UNITS: dict[str, float] = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
_SPREAD_M = (0.02, 100.0)  # the largest distance between two cameras of a studio, metres: outside, warn
_ROT_TOL = 1e-4  # ||R^T R - I|| and |det R - 1| above this: not a rotation


def _scale(units: str | None, path: PathLike, field: str = "units") -> float:
    units = "m" if units is None else units
    if units not in UNITS:
        raise ValueError(f"{path}: {field}: expected one of {sorted(UNITS)}, got {units!r}")
    return UNITS[units]


def _matrix(value: Any, shape: tuple[int, ...], path: PathLike, field: str) -> np.ndarray:
    """``value`` as a finite float64 array of ``shape`` (any layout with that many entries for vectors)."""
    if value is None:
        raise ValueError(f"{path}: missing field {field}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{path}: {field}: expected numbers, got {value!r}") from err
    if arr.size != math.prod(shape):
        raise ValueError(f"{path}: {field}: expected shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{path}: {field}: expected finite values, got NaN or inf")
    return arr.reshape(shape)


def _check_camera(path: PathLike, name: str, K: np.ndarray, dist: np.ndarray, R: np.ndarray) -> None:
    where = f"{path}: camera {name!r}"
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{where}: K: expected positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    orth = float(np.linalg.norm(R.T @ R - np.eye(3)))
    det = float(np.linalg.det(R))
    if orth > _ROT_TOL or abs(det - 1) > _ROT_TOL:
        raise ValueError(f"{where}: R: expected a rotation (R^T R = I, det = +1), got ||R^T R - I|| = {orth:.3g}, "
                         f"det = {det:.6g}")
    if dist.ndim != 1 or dist.size not in (4, 5, 8, 12):
        raise ValueError(f"{where}: dist: expected 4, 5, 8 or 12 coefficients (the tilted model's 14 are not "
                         f"supported), got {dist.size}")


def _image_sizes(image_size: ImageSize, names: tuple[str, ...], path: PathLike) -> list[tuple[int, int] | None]:
    """Per-camera (H, W) from an ``image_size`` argument: None, one (H, W), V of them, or names -> those."""
    if image_size is None:
        return [None] * len(names)
    if callable(image_size):
        image_size = image_size(names)
    arr = np.asarray(image_size)
    if arr.shape == (2,):
        arr = np.broadcast_to(arr, (len(names), 2))
    if arr.shape != (len(names), 2) or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{path}: image_size: expected (H, W) or {len(names)} of them, got {image_size!r}")
    return [(int(h), int(w)) for h, w in arr]


def _build_rig(path: PathLike, cams: list[dict[str, Any]], image_size: ImageSize = None) -> CameraRig:
    """A float64 rig from validated per-camera dicts (name, K, dist, R, t (m), image_size (H, W) or None).

    Sizes in the file and sizes given in ``image_size`` must agree where both exist.
    """
    names = tuple(str(c["name"]) for c in cams)
    given = _image_sizes(image_size, names, path)
    sizes = []
    for c, arg in zip(cams, given, strict=True):
        size = c.get("image_size")
        if size is not None and arg is not None and tuple(size) != tuple(arg):
            raise ValueError(f"{path}: camera {c['name']!r}: image_size: the file says {tuple(size)}, "
                             f"image_size= says {tuple(arg)}")
        size = size if size is not None else arg
        if size is None:
            raise ValueError(f"{path}: camera {c['name']!r}: image_size: the file has no image size; pass "
                             "image_size=(H, W) (or one per camera)")
        if size[0] <= 0 or size[1] <= 0:
            raise ValueError(f"{path}: camera {c['name']!r}: image_size: expected positive (H, W), got {size}")
        sizes.append(tuple(size))
    try:
        return CameraRig.from_arrays(np.stack([c["K"] for c in cams]), [c["dist"] for c in cams],
                                     np.stack([c["R"] for c in cams]), np.stack([c["t"] for c in cams]),
                                     sizes, names)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err


def warn_camera_spread(path: PathLike, rig: CameraRig, units: str) -> None:
    """Warn when the cameras' largest distance apart (metres, after reading the file as ``units``) is implausible
    for a capture studio (under 2 cm, though not all at one point, or over 100 m): the file is likely in another
    unit."""
    centers = rig.centers.double().cpu().numpy()
    spread = float(np.max(np.linalg.norm(centers[:, None] - centers[None], axis=-1), initial=0.0))
    if rig.num_views > 1 and spread > 0 and not _SPREAD_M[0] <= spread <= _SPREAD_M[1]:
        hint = ("a smaller unit than that (millimetres or centimetres?)" if spread > _SPREAD_M[1]
                else "a larger unit than that (metres read as millimetres?)")
        warnings.warn(f"{path}: read as {units}, the cameras are {spread:.4g} m apart: the file is likely in {hint}; "
                      "pass units= (--units on the command line)", stacklevel=2)
