"""Middlebury multi-view calibrations (``*_par.txt``: name, K, R, t per line)."""

from __future__ import annotations

from pathlib import Path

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

__all__ = ["read_middlebury_par"]


def read_middlebury_par(path: PathLike, image_size: ImageSize = (480, 640), *, units: str | None = None
                        ) -> CameraRig:
    """Read a Middlebury multi-view stereo ``*_par.txt``: a count, then ``name k11..k33 r11..r33 t1 t2 t3``.

    Camera names are the image file names (``dinoSR0001.png``). ``image_size`` defaults to (480, 640), the
    size of the dino and temple sets. No distortion.
    """
    path = Path(path)
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a readable Middlebury parameter file ({err})") from err
    if not lines or len(lines[0]) != 1 or not lines[0][0].isdigit():
        raise ValueError(f"{path}: count: expected the number of cameras on the first line")
    count, rows = int(lines[0][0]), lines[1:]
    if len(rows) != count:
        raise ValueError(f"{path}: count: the first line says {count} cameras, the file has {len(rows)}")
    scale = _scale(units, path)
    cams = []
    for i, row in enumerate(rows):
        if len(row) != 22:
            raise ValueError(f"{path}: line {i + 2}: expected a name and 21 numbers, got {len(row)} fields")
        name, nums = row[0], row[1:]
        K = _matrix(nums[:9], (3, 3), path, f"line {i + 2} K")
        R = _matrix(nums[9:18], (3, 3), path, f"line {i + 2} R")
        t = _matrix(nums[18:], (3,), path, f"line {i + 2} t") * scale
        dist = np.zeros(5)
        _check_camera(path, name, K, dist, R)
        cams.append({"name": name, "K": K, "dist": dist, "R": R, "t": t, "image_size": None})
    rig = _build_rig(path, cams, image_size)
    warn_camera_spread(path, rig, units or "m")
    return rig
