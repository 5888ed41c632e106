"""The camera TOML that anipose/aniposelib, Pose2Sim, FreeMoCap and Caliscope share: one table per camera.

Each camera table holds ``name``, ``size = [width, height]`` (ints or floats), ``matrix`` (3x3 K, pixels),
``distortions`` (4 or 5 OpenCV coefficients), ``rotation`` (Rodrigues vector, world -> camera), ``translation``
and ``fisheye``; tables are named ``[cam_0]``, ``[cam_1]`` ... (aniposelib) or after the camera (Pose2Sim), and
come in file order. A ``[metadata]`` table is ignored. The files state no unit: translations are read in
``units`` (default metres), with a warning when the cameras' spread looks like another unit.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tomllib

from limbtorch.cameras import CameraRig
from limbtorch.io._atomic import atomic_file
from limbtorch.io.calibration._common import (
    ImageSize,
    PathLike,
    _build_rig,
    _check_camera,
    _matrix,
    _scale,
    warn_camera_spread,
)

__all__ = ["read_camera_toml", "write_camera_toml"]

def read_camera_toml(path: PathLike, *, units: str | None = None, image_size: ImageSize = None) -> CameraRig:
    """Read an anipose/Pose2Sim camera TOML.

    Args:
        path: the ``.toml`` file.
        units: translation units ("m" default, "cm", "mm"): the files carry none.
        image_size: (H, W) or one per camera, checked against the file's ``size``.

    Returns:
        float64 CameraRig, translations in metres, cameras in file order. ValueError naming the file and table
        for a missing or malformed field, and for ``fisheye = true`` (OpenCV's fisheye model is not supported:
        reading it as a pinhole camera would place every point wrongly).
    """
    path = Path(path)
    scale = _scale(units, path)
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a readable TOML file ({err})") from err
    tables = [(key, value) for key, value in doc.items() if isinstance(value, dict) and key != "metadata"]
    if not tables:
        raise ValueError(f"{path}: no camera tables (expected [cam_0] ... or one table per camera)")
    cams = [_camera(path, key, table, scale) for key, table in tables]
    rig = _build_rig(path, cams, image_size)
    warn_camera_spread(path, rig, units or "m")
    return rig


def _camera(path: Path, key: str, table: dict[str, Any], scale: float) -> dict[str, Any]:
    where = f"[{key}]"
    for field in ("matrix", "distortions", "rotation", "translation", "size"):
        if field not in table:
            raise ValueError(f"{path}: {where}: missing field {field}")
    if table.get("fisheye", False) is True:
        raise ValueError(f"{path}: {where}: fisheye = true: OpenCV's fisheye lens model is not supported (limbtorch "
                         "has the pinhole model with radial-tangential distortion); recalibrate with the standard "
                         "model or convert the camera")
    name = str(table.get("name", key))
    K = _matrix(table["matrix"], (3, 3), path, f"{where} matrix")
    dist = np.asarray(table["distortions"], dtype=np.float64).ravel()
    dist = _matrix(dist, (dist.size,), path, f"{where} distortions")
    if dist.size not in (4, 5):
        raise ValueError(f"{path}: {where}: distortions: expected 4 or 5 values (k1 k2 p1 p2 [k3]), got {dist.size}")
    rvec = _matrix(table["rotation"], (3,), path, f"{where} rotation")
    R = cv2.Rodrigues(rvec)[0]
    t = _matrix(table["translation"], (3,), path, f"{where} translation") * scale
    size = _matrix(table["size"], (2,), path, f"{where} size")  # [width, height]
    if np.any(np.abs(size - np.round(size)) > 1e-6) or np.any(size <= 0):
        raise ValueError(f"{path}: {where}: size: expected positive whole [width, height], got {size.tolist()}")
    _check_camera(path, name, K, dist, R)
    return {"name": name, "K": K, "dist": dist, "R": R, "t": t, "image_size": (int(size[1]), int(size[0]))}


def write_camera_toml(path: PathLike, rig: CameraRig) -> Path:
    """Write ``rig`` as an anipose/Pose2Sim camera TOML (``[cam_0]`` ... in camera order, translations in metres,
    ``fisheye = false``, a ``[metadata]`` table), atomically. The rig's first 5 distortion coefficients are written;
    ValueError for a rig with more nonzero terms (the format holds no more). Returns the path written."""
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    path = Path(path)
    if path.suffix.lower() != ".toml":
        raise ValueError(f"path: expected a .toml file name, got {path}")
    rig = rig.to("cpu", dtype=rig.dtype)
    lines = []
    for v, name in enumerate(rig.names):
        dist = rig.dist[v].double().numpy()
        if np.any(dist[5:] != 0):
            raise ValueError(f"rig: camera {name!r} has distortion terms past k3 ({dist.tolist()}); the camera TOML "
                             "holds k1 k2 p1 p2 k3 only")
        rvec = cv2.Rodrigues(rig.R[v].double().numpy())[0].ravel()
        h, w = rig.sizes[v]
        lines += [f"[cam_{v}]", f"name = {_string(name)}", f"size = [{w}, {h}]",
                  f"matrix = [{', '.join(_floats(row) for row in rig.K[v].double().tolist())}]",
                  f"distortions = {_floats(np.pad(dist[:5], (0, max(0, 5 - dist.size))).tolist())}",
                  f"rotation = {_floats(rvec.tolist())}", f"translation = {_floats(rig.t[v].double().tolist())}",
                  "fisheye = false", ""]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    with atomic_file(path) as tmp:
        Path(tmp).write_text("\n".join(lines))
    return path


def _floats(values: list[float]) -> str:
    """A TOML array of floats, each as Python's shortest round-trip repr."""
    if not all(math.isfinite(x) for x in values):
        raise ValueError(f"rig: expected finite values, got {values}")
    return "[" + ", ".join(repr(float(x)) for x in values) + "]"


def _string(text: str) -> str:
    """A TOML basic string."""
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
