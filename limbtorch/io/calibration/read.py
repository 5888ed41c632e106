"""``read_calibration``: any supported calibration, by what the path is."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from limbtorch.cameras import CameraRig
from limbtorch.io.calibration._common import (
    ImageSize,
    PathLike,
    _scale,
)
from limbtorch.io.calibration.camera_toml import read_camera_toml
from limbtorch.io.calibration.easymocap import read_easymocap
from limbtorch.io.calibration.limbtorch_json import read_limbtorch_json
from limbtorch.io.calibration.middlebury import read_middlebury_par
from limbtorch.io.calibration.opencv import (
    read_filestorage,
    read_opencv_cameras,
)
from limbtorch.io.calibration.panoptic import is_panoptic_json, read_panoptic_json
from limbtorch.io.calibration.qualisys import read_qualisys_qca

__all__ = ["read_calibration"]


def read_calibration(path_or_paths: PathLike | Sequence[PathLike], *, units: str | None = None,
                     image_size: ImageSize = None) -> CameraRig:
    """Read a calibration in any supported format, dispatching on what ``path_or_paths`` is.

    - ``*.json``: limbtorch JSON (its own ``units`` field; ``units`` must agree when given), or a CMU Panoptic
      ``calibration_<seq>.json`` (every camera; ``units`` default "cm"; ``read_panoptic_json`` picks cameras).
    - ``*.qca.txt``: Qualisys (millimetres, as the format states; ``units`` must be None or "mm").
    - ``*.toml``: the anipose/Pose2Sim camera TOML (no unit in the file: ``units``, default metres).
    - ``*_par.txt``: Middlebury (``image_size`` default (480, 640)).
    - a folder with ``intri.yml`` + ``extri.yml``, or ``intri.yml`` itself: EasyMocap.
    - a folder with ``calibration.json``, ``calibration.toml`` or ``calibration.{yml,yaml,xml}``: that file.
    - ``*.xml`` / ``*.yml`` / ``*.yaml``, or a list of them: OpenCV FileStorage, one file per camera (a single
      file with a ``names`` list and ``K_<cam>`` ... keys is read as EasyMocap intri + extri in one file).

    Args:
        path_or_paths: a file, a folder, or a list of per-camera files in camera order.
        units: translation units of the file(s): "m" (default), "cm" or "mm".
        image_size: (H, W), or one per camera, or a function from the camera names to those; needed for formats
            without image sizes, and checked against the file where it has them.

    Returns:
        float64 CameraRig, translations in metres.
    """
    if not isinstance(path_or_paths, (str, Path)):
        paths = [Path(p) for p in path_or_paths]
        if len(paths) == 1:
            return read_calibration(paths[0], units=units, image_size=image_size)
        return read_opencv_cameras(paths, units=units, image_size=image_size)
    path = Path(path_or_paths)
    if path.is_dir():
        if (path / "intri.yml").is_file():
            return read_easymocap(path, units=units, image_size=image_size)
        for name in ("calibration.json", "calibration.toml", "calibration.yml", "calibration.yaml", "calibration.xml"):
            if (path / name).is_file():
                return read_calibration(path / name, units=units, image_size=image_size)
        raise FileNotFoundError(f"{path}: no calibration found (calibration.json/.toml/.yml/.xml or "
                                "intri.yml+extri.yml)")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: calibration file not found")
    suffix = path.suffix.lower()
    if path.name.lower().endswith(".qca.txt"):
        if units not in (None, "mm"):
            raise ValueError(f"{path}: units: a Qualisys .qca.txt states millimetres, the call says {units!r}")
        return read_qualisys_qca(path, image_size=image_size)
    if suffix == ".json":
        try:
            doc = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError):
            doc = None  # read_limbtorch_json names the problem
        if is_panoptic_json(doc):
            return read_panoptic_json(path, units=units, image_size=image_size)
        rig = read_limbtorch_json(path, image_size=image_size)
        if units is not None:
            _scale(units, path)
            file_units = json.loads(path.read_text()).get("units", "m")
            if file_units != units:
                raise ValueError(f"{path}: units: the file says {file_units!r}, the call says {units!r}")
        return rig
    if suffix == ".toml":
        return read_camera_toml(path, units=units, image_size=image_size)
    if path.name.endswith("_par.txt"):
        return read_middlebury_par(path, (480, 640) if image_size is None else image_size, units=units)
    if path.name in ("intri.yml", "intri.yaml"):
        return read_easymocap(path, path.parent / f"extri{path.suffix}", units=units, image_size=image_size)
    if suffix in (".xml", ".yml", ".yaml"):
        if "names" in read_filestorage(path):  # EasyMocap-style keys, intrinsics and extrinsics in one file
            return read_easymocap(path, path, units=units, image_size=image_size)
        return read_opencv_cameras([path], units=units, image_size=image_size)
    raise ValueError(f"{path}: format: unknown calibration format (expected .json, .toml, .qca.txt, .xml, .yml, "
                     "intri.yml or *_par.txt)")
