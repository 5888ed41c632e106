"""limbtorch's own calibration JSON: an ordered list of cameras, units and image sizes (read and write)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from limbtorch.cameras import CameraRig
from limbtorch.io._atomic import atomic_file
from limbtorch.io.calibration._common import (
    ImageSize,
    PathLike,
    _build_rig,
    _check_camera,
    _matrix,
    _scale,
)

__all__ = ["read_limbtorch_json", "write_calibration"]
_FORMAT = "limbtorch-calibration"
_VERSION = 1


def write_calibration(path: PathLike, rig: CameraRig) -> Path:
    """Write a rig as limbtorch JSON (DESIGN.md format, metres, an ordered list of cameras).

    Floats are written with Python's shortest round-trip repr, so reading the file back gives the identical
    float64 values. Returns the path written.
    """
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    rig = rig.to("cpu", dtype=rig.dtype)
    cameras = []
    for v, name in enumerate(rig.names):
        cameras.append({
            "name": name,
            "image_size": list(rig.sizes[v]),
            "K": rig.K[v].double().tolist(),
            "dist": rig.dist[v].double().tolist(),
            "R": rig.R[v].double().tolist(),
            "t": rig.t[v].double().tolist(),
        })
    doc = {"format": _FORMAT, "version": _VERSION, "units": "m", "cameras": cameras}
    path = Path(path)
    if path.suffix.lower() != ".json":  # JSON under a .yml or .xml name could not be read back
        raise ValueError(f"path: expected a .json file name (limbtorch writes JSON calibrations), got {path}")
    with atomic_file(path) as tmp:
        Path(tmp).write_text(json.dumps(doc, indent=1) + "\n")
    return path


def read_limbtorch_json(path: PathLike, *, image_size: ImageSize = None) -> CameraRig:
    """Read a limbtorch calibration JSON; translations are converted from the file's ``units`` to metres.

    ``image_size``, when given, must agree with the sizes in the file.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a readable JSON file ({err})") from err
    if not isinstance(doc, dict) or doc.get("format") != _FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"{path}: format: expected {_FORMAT!r}, got {got!r}")
    if doc.get("version") != _VERSION:
        raise ValueError(f"{path}: version: expected {_VERSION}, got {doc.get('version')!r} (newer or unknown)")
    scale = _scale(doc.get("units", "m"), path)
    cams_in = doc.get("cameras")
    if not isinstance(cams_in, list) or not cams_in:
        raise ValueError(f"{path}: cameras: expected a non-empty list of cameras, got {cams_in!r}")
    cams = []
    for i, cam in enumerate(cams_in):
        if not isinstance(cam, dict):
            raise ValueError(f"{path}: cameras[{i}]: expected an object, got {cam!r}")
        name = cam.get("name", f"cam{i}")
        fld = f"cameras[{i}]"
        for key in ("image_size", "K", "dist", "R", "t"):
            if key not in cam:
                raise ValueError(f"{path}: missing field {fld}.{key}")
        K = _matrix(cam["K"], (3, 3), path, f"{fld}.K")
        dist = np.asarray(_matrix(cam["dist"], (len(np.ravel(cam["dist"])),), path, f"{fld}.dist"))
        R = _matrix(cam["R"], (3, 3), path, f"{fld}.R")
        t = _matrix(cam["t"], (3,), path, f"{fld}.t") * scale
        size = _matrix(cam["image_size"], (2,), path, f"{fld}.image_size")
        if (size != np.round(size)).any():
            raise ValueError(f"{path}: {fld}.image_size: expected integers (H, W), got {cam['image_size']}")
        _check_camera(path, name, K, dist, R)
        cams.append({"name": name, "K": K, "dist": dist, "R": R, "t": t, "image_size": tuple(int(s) for s in size)})
    return _build_rig(path, cams, image_size)
