"""CMU Panoptic Studio calibrations: ``calibration_<sequence>.json``.

The file holds ``cameras[]``, each with ``name`` ("00_03", "50_01" ...), ``type`` ("vga", "hd", "kinect-color"),
``resolution`` [width, height], ``K`` (3x3), ``distCoef`` (5 OpenCV coefficients), ``R`` (3x3, world -> camera)
and ``t`` (3x1), in the dome's unit, centimetres (the files state none). Projection is OpenCV's:
``x_cam = R X + t``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from limbtorch.cameras import CameraRig
from limbtorch.io.calibration._common import (
    ImageSize,
    PathLike,
    _build_rig,
    _check_camera,
    _matrix,
    _scale,
    warn_camera_spread,
)

__all__ = ["is_panoptic_json", "read_panoptic_json"]


def is_panoptic_json(doc: Any) -> bool:
    """Whether a parsed JSON document is a Panoptic calibration (cameras with ``distCoef``)."""
    cams = doc.get("cameras") if isinstance(doc, dict) else None
    return isinstance(cams, list) and bool(cams) and isinstance(cams[0], dict) and "distCoef" in cams[0]


def read_panoptic_json(path: PathLike, *, cameras: Sequence[str] | None = None, camera_type: str | None = None,
                       units: str | None = None, image_size: ImageSize = None) -> CameraRig:
    """Read a CMU Panoptic ``calibration_<sequence>.json``.

    Args:
        path: the JSON file.
        cameras: camera names to keep, in this order (e.g. ``["00_03", "00_16"]``); default all of ``camera_type``.
        camera_type: keep cameras of this ``type`` only ("hd", "vga", "kinect-color"); default every type (the
            file's order).
        units: translation units; default "cm", the dome's unit.
        image_size: (H, W) or one per camera, checked against the file's ``resolution``.

    Returns:
        float64 CameraRig, translations in metres. ValueError naming the file and camera for a missing or
        malformed field, a camera name not in the file, or a selection that keeps no camera.
    """
    path = Path(path)
    units = "cm" if units is None else units
    scale = _scale(units, path)
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a readable JSON file ({err})") from err
    if not is_panoptic_json(doc):
        raise ValueError(f"{path}: cameras: expected a list of Panoptic cameras (name, type, K, distCoef, R, t)")
    entries = doc["cameras"]
    if camera_type is not None:
        types = sorted({str(c.get("type")) for c in entries})
        entries = [c for c in entries if c.get("type") == camera_type]
        if not entries:
            raise ValueError(f"camera_type: {path} has no cameras of type {camera_type!r}; it has {types}")
    if cameras is not None:
        if isinstance(cameras, str):
            raise TypeError(f"cameras: expected a list of camera names, got the string {cameras!r}")
        by_name = {str(c.get("name")): c for c in entries}
        unknown = [n for n in cameras if str(n) not in by_name]
        if unknown:
            raise ValueError(f"cameras: {path} has no cameras {unknown}"
                             f"{'' if camera_type is None else f' of type {camera_type!r}'}")
        entries = [by_name[str(n)] for n in cameras]
    if not entries:
        raise ValueError(f"cameras: expected at least one camera, got none from {path}")
    rig = _build_rig(path, [_camera(path, c, scale) for c in entries], image_size)
    warn_camera_spread(path, rig, units)
    return rig


def _camera(path: Path, cam: dict[str, Any], scale: float) -> dict[str, Any]:
    name = str(cam.get("name", "?"))
    where = f"camera {name!r}"
    for field in ("K", "distCoef", "R", "t", "resolution"):
        if field not in cam:
            raise ValueError(f"{path}: {where}: missing field {field}")
    K = _matrix(cam["K"], (3, 3), path, f"{where} K")
    dist = np.asarray(cam["distCoef"], dtype=np.float64).ravel()
    dist = _matrix(dist, (dist.size,), path, f"{where} distCoef")
    R = _matrix(cam["R"], (3, 3), path, f"{where} R")
    t = _matrix(cam["t"], (3,), path, f"{where} t") * scale
    width, height = _matrix(cam["resolution"], (2,), path, f"{where} resolution")
    _check_camera(path, name, K, dist, R)
    return {"name": name, "K": K, "dist": dist, "R": R, "t": t, "image_size": (int(height), int(width))}
