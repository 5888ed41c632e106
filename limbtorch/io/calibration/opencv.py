"""OpenCV FileStorage calibrations (XML/YAML): the nodes, and one file per camera with the usual key names."""

from __future__ import annotations

import math
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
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

__all__ = ["read_filestorage", "read_opencv_cameras"]
_RODRIGUES_AGREE_RAD = 1e-3  # a Rodrigues vector and a matrix in one file must agree this closely


# Per-camera OpenCV keys, in order of preference.
_K_KEYS = ("CameraMatrix", "K", "camera_matrix", "cameraMatrix", "intrinsic_matrix")
_DIST_KEYS = ("DistortionCoeffs", "dist", "distortion_coefficients", "dist_coeffs", "distCoeffs", "D")
_RVEC_KEYS = ("Rotation", "RotationVectors", "rvec", "rvecs", "R")
_RMAT_KEYS = ("RotationMatrix", "Rot", "R", "Rotation")
_T_KEYS = ("Translation", "TranslationVectors", "T", "tvec", "tvecs", "t")
_SIZE_KEYS = ("image_size", "ImageSize", "imageSize")  # OpenCV writes cv::Size as (width, height)


def _cv_node(node: Any) -> Any:
    if node.isMap():
        mat = node.mat()
        if mat is not None:
            return np.asarray(mat)
        return {k: _cv_node(node.getNode(k)) for k in node.keys()}
    if node.isSeq():
        return [_cv_node(node.at(i)) for i in range(node.size())]
    if node.isString():
        return node.string()
    if node.isInt() or node.isReal():
        return node.real()
    return None


def _xml_node(elem: ET.Element) -> Any:
    if "opencv-matri" in elem.get("type_id", ""):  # opencv-matrix, opencv-matrices, opencv-nd-matrix
        rows, cols = int(elem.findtext("rows", "0")), int(elem.findtext("cols", "0"))
        data = np.array((elem.findtext("data") or "").split(), dtype=np.float64)
        channels = data.size // max(rows * cols, 1)
        return data.reshape(rows, cols, channels) if channels > 1 else data.reshape(rows, cols)
    children = list(elem)
    if children:
        if all(c.tag == "_" for c in children):
            return [_xml_node(c) for c in children]
        return {c.tag: _xml_node(c) for c in children}
    words = (elem.text or "").split()
    try:
        nums = [float(w) for w in words]
    except ValueError:
        return (elem.text or "").strip().strip('"')
    return nums[0] if len(nums) == 1 else np.array(nums)


def read_filestorage(path: PathLike) -> dict[str, Any]:
    """Top-level entries of an OpenCV FileStorage file (XML or YAML) as numpy arrays, floats, strings, lists.

    Uses ``cv2.FileStorage``; XML that OpenCV refuses (e.g. unusual ``type_id``) is parsed with ``xml.etree``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: calibration file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        try:
            if not fs.isOpened():
                raise cv2.error("could not open")
            root = fs.root()
            out = {k: _cv_node(root.getNode(k)) for k in root.keys()}
        finally:
            fs.release()
        return out
    except (cv2.error, SystemError) as err:  # OpenCV 5 raises SystemError for empty or truncated files
        if path.suffix.lower() != ".xml":
            raise ValueError(f"{path}: not a readable OpenCV FileStorage file ({str(err).strip()})") from err
    try:
        root = ET.parse(path).getroot()
        return {c.tag: _xml_node(c) for c in root}
    except (ET.ParseError, ValueError) as err:
        raise ValueError(f"{path}: not a readable OpenCV FileStorage XML file ({err})") from err


def _pick(entries: Mapping[str, Any], keys: Sequence[str], want: int | None = None) -> tuple[str | None, Any]:
    """First entry among ``keys`` (optionally with ``want`` elements)."""
    for key in keys:
        value = entries.get(key)
        if value is not None and (want is None or np.size(value) == want):
            return key, value
    return None, None


def _rotation(entries: Mapping[str, Any], path: PathLike, rvec_keys: Sequence[str] = _RVEC_KEYS,
              rmat_keys: Sequence[str] = _RMAT_KEYS) -> np.ndarray:
    """R (3, 3) from a Rodrigues vector and/or a matrix; the matrix wins and both must agree."""
    rkey, rvec = _pick(entries, rvec_keys, 3)
    mkey, rmat = _pick(entries, rmat_keys, 9)
    if rkey is None and mkey is None:
        present = [k for k in (*rvec_keys, *rmat_keys) if k in entries]
        if present:  # a rotation key of the wrong size
            _matrix(entries[present[0]], (3, 3), path, present[0])
        raise ValueError(f"{path}: missing field {rvec_keys[0]} (rotation: one of "
                         f"{list(dict.fromkeys((*rvec_keys, *rmat_keys)))})")
    if mkey is None:
        return cv2.Rodrigues(_matrix(rvec, (3,), path, rkey))[0]
    R = _matrix(rmat, (3, 3), path, mkey)
    if rkey is not None and rkey != mkey:
        R_rv = cv2.Rodrigues(_matrix(rvec, (3,), path, rkey))[0]
        angle = math.acos(max(-1.0, min(1.0, (np.trace(R_rv.T @ R) - 1) / 2)))
        if angle > _RODRIGUES_AGREE_RAD:
            warnings.warn(f"{path}: {rkey} and {mkey} disagree by {angle:.4g} rad; using {mkey}", stacklevel=3)
    return R


def _size_from_entries(entries: Mapping[str, Any]) -> tuple[int, int] | None:
    """(H, W) from image_height/image_width, or image_size/ImageSize written by OpenCV as (width, height)."""
    h, w = entries.get("image_height"), entries.get("image_width")
    if h is not None and w is not None:
        return int(np.ravel(h)[0]), int(np.ravel(w)[0])
    _, wh = _pick(entries, _SIZE_KEYS, 2)
    if wh is not None:
        w, h = np.ravel(wh)
        return int(h), int(w)
    return None


def _opencv_camera(path: Path, name: str, entries: Mapping[str, Any], scale: float) -> dict[str, Any]:
    kkey, K = _pick(entries, _K_KEYS)
    K = _matrix(K, (3, 3), path, kkey or "CameraMatrix")
    dkey, dist = _pick(entries, _DIST_KEYS)
    dist = _matrix(dist, (np.size(dist),), path, dkey or "DistortionCoeffs") if dist is not None else np.zeros(5)
    R = _rotation(entries, path)
    tkey, t = _pick(entries, _T_KEYS)
    t = _matrix(t, (3,), path, tkey or "Translation") * scale
    _check_camera(path, name, K, dist, R)
    return {"name": name, "K": K, "dist": dist, "R": R, "t": t, "image_size": _size_from_entries(entries)}


def read_opencv_cameras(paths: PathLike | Sequence[PathLike], *, units: str | None = None,
                        image_size: ImageSize = None, names: Sequence[str] | None = None) -> CameraRig:
    """Read one OpenCV FileStorage file (XML/YAML) per camera, as ``utrecht/camN/config.xml``.

    Keys accepted: CameraMatrix/K/camera_matrix; DistortionCoeffs/dist/distortion_coefficients (absent: no
    distortion); Rotation (Rodrigues 3x1 or 3x3)/RotationVectors/rvec or RotationMatrix/R; Translation/
    TranslationVectors/T/tvec. When both a Rodrigues vector and a matrix are present the matrix is used, with a
    warning if they disagree by more than 1e-3 rad.

    Args:
        paths: one file per camera, in camera order.
        units: units of the translations in the files: "m" (default), "cm" or "mm".
        image_size: (H, W) for every camera or one per camera; needed when the files hold no image size.
        names: camera names; default: each file's parent folder name (``cam1``), or its stem if those repeat.

    Returns:
        float64 rig, translations in metres.
    """
    paths = [Path(paths)] if isinstance(paths, (str, Path)) else [Path(p) for p in paths]
    if not paths:
        raise ValueError("paths: expected at least one calibration file, got none")
    scale = _scale(units, paths[0])
    if names is None:
        names = [p.parent.name for p in paths]
        if len(set(names)) != len(names):
            names = [p.stem for p in paths]
        if len(set(names)) != len(names):
            names = [f"cam{i}" for i in range(len(paths))]
    if len(names) != len(paths):
        raise ValueError(f"names: expected {len(paths)} camera names, got {len(names)}")
    cams = [_opencv_camera(p, n, read_filestorage(p), scale) for p, n in zip(paths, names, strict=True)]
    where = paths[0] if len(paths) == 1 else f"{paths[0]} (and {len(paths) - 1} more)"
    rig = _build_rig(where, cams, image_size)
    warn_camera_spread(where, rig, units or "m")
    return rig
