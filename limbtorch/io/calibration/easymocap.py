"""EasyMocap calibrations: intri.yml and extri.yml, every camera in one pair of files."""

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
)
from limbtorch.io.calibration.opencv import (
    _rotation,
    read_filestorage,
)

__all__ = ["read_easymocap"]


def read_easymocap(intri: PathLike, extri: PathLike | None = None, *, units: str | None = None,
                   image_size: ImageSize = None) -> CameraRig:
    """Read EasyMocap ``intri.yml`` + ``extri.yml``.

    Keys: ``names`` (camera order, never sorted), ``K_<cam>``, ``dist_<cam>`` (optional ``H_<cam>``,
    ``W_<cam>``) in intri; ``R_<cam>`` (Rodrigues) or ``Rot_<cam>`` (3x3), ``T_<cam>`` in extri.

    Args:
        intri: path of intri.yml, or a folder holding intri.yml and extri.yml.
        extri: path of extri.yml (default: beside intri).
        units: translation units ("m" default, "cm", "mm").
        image_size: (H, W) or one per camera, when the files hold none.
    """
    intri = Path(intri)
    if intri.is_dir():
        intri = intri / "intri.yml"
    extri = intri.parent / "extri.yml" if extri is None else Path(extri)
    scale = _scale(units, intri)
    fi, fe = read_filestorage(intri), read_filestorage(extri)
    names = fi.get("names", fe.get("names"))
    if names is None:
        raise ValueError(f"{intri}: missing field names")
    names = [names] if isinstance(names, str) else [str(n) for n in names]
    if not names:
        raise ValueError(f"{intri}: names: expected at least one camera name, got none")
    cams = []
    for name in names:
        K = _matrix(fi.get(f"K_{name}"), (3, 3), intri, f"K_{name}")
        dist = fi.get(f"dist_{name}")
        dist = _matrix(dist, (np.size(dist),), intri, f"dist_{name}") if dist is not None else np.zeros(5)
        R = _rotation(fe, extri, (f"R_{name}",), (f"Rot_{name}", f"R_{name}"))
        t = _matrix(fe.get(f"T_{name}"), (3,), extri, f"T_{name}") * scale
        _check_camera(intri, name, K, dist, R)
        size = None
        if f"H_{name}" in fi and f"W_{name}" in fi:
            size = int(np.ravel(fi[f"H_{name}"])[0]), int(np.ravel(fi[f"W_{name}"])[0])
        cams.append({"name": name, "K": K, "dist": dist, "R": R, "t": t, "image_size": size})
    return _build_rig(intri, cams, image_size)
