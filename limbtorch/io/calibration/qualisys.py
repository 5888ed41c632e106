"""Qualisys calibrations: the ``.qca.txt`` XML that QTM exports, read as Pose2Sim converts it.

Per ``<camera>`` (only video cameras: ``model`` "Miqus Video", "Miqus Video UnderWater" or "none"; marker-only
cameras are skipped): ``serial`` (the camera's name), ``video_resolution`` ("1080p", "720p", "540p"; default
1080p), ``<fov_video left top right bottom>`` (the video crop on the sensor, inclusive, 1080p sensor pixels),
``<intrinsic>`` with ``focalLengthU/V``, ``centerPointU/V``, ``radialDistortion1/2``, ``tangentalDistortion1/2``
in 1/64-pixel units, and ``<transform x y z r11 .. r33>``: the camera's position in millimetres (the format's
unit) and its rotation. With ``s = 1080 / resolution`` and binning ``b``:

- size = ((right - left + 1) / b / s, (bottom - top + 1) / b / s); fx = focalLengthU / 64 / b / s,
  cx = (centerPointU / 64 / b - left) / s (likewise y); distortions = value / 64 / b;
- R = Rx(180 deg) @ [[r11 r12 r13], [r21 r22 r23], [r31 r32 r33]], t = -R @ position: QTM's camera axes (y up,
  looking down -z) turned into OpenCV's (y down, looking down +z).

These are the numbers Pose2Sim's ``calib_qca_to_toml`` writes. Cameras come in natural order of their serials.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from limbtorch.cameras import CameraRig
from limbtorch.io.calibration._common import (
    ImageSize,
    PathLike,
    _build_rig,
    _check_camera,
    warn_camera_spread,
)

__all__ = ["read_qualisys_qca"]

_VIDEO_MODELS = ("Miqus Video", "Miqus Video UnderWater", "none")
_FLIP_X = np.diag([1.0, -1.0, -1.0])  # rotation by 180 degrees about x


def read_qualisys_qca(path: PathLike, *, binning_factor: int = 1, image_size: ImageSize = None) -> CameraRig:
    """Read a Qualisys ``.qca.txt`` calibration (positions in millimetres, as the format states).

    Args:
        path: the ``.qca.txt`` file.
        binning_factor: the sensor binning used while recording (1 or 2; Pose2Sim's ``binning_factor``).
        image_size: (H, W) or one per camera, checked against the sizes the file gives.

    Returns:
        float64 CameraRig of the video cameras, translations in metres. ValueError naming the file and camera
        for unreadable XML, a missing element or attribute, or a file without video cameras.
    """
    path = Path(path)
    if isinstance(binning_factor, bool) or not isinstance(binning_factor, int) or binning_factor < 1:
        raise ValueError(f"binning_factor: expected a positive int, got {binning_factor!r}")
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not a readable Qualisys .qca.txt XML file ({err})") from err
    cams = [c for c in root.findall("cameras/camera") if c.get("model") in _VIDEO_MODELS]
    if not cams:
        models = sorted({str(c.get("model")) for c in root.findall("cameras/camera")})
        raise ValueError(f"{path}: cameras: no video cameras (models {_VIDEO_MODELS}); the file has {models}")
    cams.sort(key=lambda c: _natural(str(c.get("serial"))))
    rig = _build_rig(path, [_camera(path, c, binning_factor) for c in cams], image_size)
    warn_camera_spread(path, rig, "mm")
    return rig


def _natural(text: str) -> list[int | str]:
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", text)]


def _camera(path: Path, cam: ET.Element, binning: int) -> dict:
    name = str(cam.get("serial", "?"))
    where = f"camera {name!r}"

    def number(tag: str, attr: str) -> float:
        elem = cam if tag == "" else cam.find(tag)
        if elem is None:
            raise ValueError(f"{path}: {where}: missing element <{tag}>")
        value = elem.get(attr)
        if value is None:
            raise ValueError(f"{path}: {where}: missing attribute {attr} of <{tag or 'camera'}>")
        try:
            out = float(value)
        except ValueError as err:
            raise ValueError(f"{path}: {where}: {attr}: expected a number, got {value!r}") from err
        if not np.isfinite(out):
            raise ValueError(f"{path}: {where}: {attr}: expected a finite number, got {value!r}")
        return out

    resolution = cam.get("video_resolution") or "1080p"
    if not re.fullmatch(r"\d+p", resolution):
        raise ValueError(f"{path}: {where}: video_resolution: expected e.g. '1080p', got {resolution!r}")
    s = 1080 / int(resolution[:-1])
    left, top = number("fov_video", "left"), number("fov_video", "top")
    width = (number("fov_video", "right") - left + 1) / binning / s
    height = (number("fov_video", "bottom") - top + 1) / binning / s
    if min(width, height) <= 0 or abs(width - round(width)) > 1e-6 or abs(height - round(height)) > 1e-6:
        raise ValueError(f"{path}: {where}: fov_video: expected a positive whole image size, got "
                         f"{width:g} x {height:g}")
    fx = number("intrinsic", "focalLengthU") / 64 / binning / s
    fy = number("intrinsic", "focalLengthV") / 64 / binning / s
    cx = (number("intrinsic", "centerPointU") / 64 / binning - left) / s
    cy = (number("intrinsic", "centerPointV") / 64 / binning - top) / s
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    dist = np.array([number("intrinsic", a) for a in ("radialDistortion1", "radialDistortion2",
                                                      "tangentalDistortion1", "tangentalDistortion2")]) / 64 / binning
    rotation = np.array([[number("transform", f"r{i}{j}") for j in (1, 2, 3)] for i in (1, 2, 3)])
    position = np.array([number("transform", a) for a in "xyz"]) * 1e-3  # mm -> m
    R = _FLIP_X @ rotation
    _check_camera(path, name, K, dist, R)
    return {"name": name, "K": K, "dist": dist, "R": R, "t": -R @ position,
            "image_size": (int(round(height)), int(round(width)))}
