"""EasyMocap calibrations: intri.yml and extri.yml, every camera in one pair of files."""

from __future__ import annotations

from pathlib import Path

import cv2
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
    warn_camera_spread,
)
from limbtorch.io.calibration.opencv import (
    _rotation,
    read_filestorage,
)

__all__ = ["read_easymocap", "write_easymocap"]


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
    rig = _build_rig(intri, cams, image_size)
    warn_camera_spread(intri, rig, units or "m")
    return rig


def write_easymocap(folder: PathLike, rig: CameraRig) -> tuple[Path, Path]:
    """Write ``rig`` as EasyMocap ``intri.yml`` and ``extri.yml`` in ``folder`` (created if needed), atomically.

    intri: ``names``, ``K_<cam>``, ``dist_<cam>`` (1 x 5), ``H_<cam>``, ``W_<cam>`` (image size; EasyMocap ignores
    it, limbtorch reads it back); extri: ``names``, ``R_<cam>`` (Rodrigues 3 x 1), ``Rot_<cam>`` (3 x 3),
    ``T_<cam>`` (3 x 1, metres). ValueError for distortion terms past k3 (EasyMocap holds five). Returns the two
    paths.
    """
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"folder: expected a folder to write intri.yml and extri.yml in, got the file {folder}")
    folder.mkdir(parents=True, exist_ok=True)
    rig = rig.to("cpu", dtype=rig.dtype)
    for v, name in enumerate(rig.names):
        if np.any(rig.dist[v, 5:].double().numpy() != 0):
            raise ValueError(f"rig: camera {name!r} has distortion terms past k3; EasyMocap holds k1 k2 p1 p2 k3")
    intri, extri = folder / "intri.yml", folder / "extri.yml"
    with atomic_file(intri, suffix=".yml") as tmp_in, atomic_file(extri, suffix=".yml") as tmp_ex:
        fi = cv2.FileStorage(tmp_in, cv2.FILE_STORAGE_WRITE)
        fe = cv2.FileStorage(tmp_ex, cv2.FILE_STORAGE_WRITE)
        for fs in (fi, fe):
            fs.startWriteStruct("names", cv2.FileNode_SEQ)
            for name in rig.names:
                fs.write("", name)
            fs.endWriteStruct()
        for v, name in enumerate(rig.names):
            dist = np.zeros((1, 5))
            own = rig.dist[v, :5].double().numpy()
            dist[0, : own.size] = own
            fi.write(f"K_{name}", rig.K[v].double().numpy())
            fi.write(f"dist_{name}", dist)
            fi.write(f"H_{name}", int(rig.sizes[v][0]))
            fi.write(f"W_{name}", int(rig.sizes[v][1]))
            R = rig.R[v].double().numpy()
            fe.write(f"R_{name}", cv2.Rodrigues(R)[0])
            fe.write(f"Rot_{name}", R)
            fe.write(f"T_{name}", rig.t[v].double().numpy().reshape(3, 1))
        fi.release()
        fe.release()
    return intri, extri
