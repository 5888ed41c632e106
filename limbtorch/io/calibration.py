"""Calibration files: limbtorch JSON (read/write), OpenCV FileStorage XML/YAML, EasyMocap, Middlebury.

Every reader returns a float64 :class:`~limbtorch.cameras.CameraRig` with translations in metres. Files whose
contents are wrong raise ``ValueError`` naming the file and the field (missing key, wrong matrix size, NaN/inf,
a rotation that is not one, a non-positive focal length, unknown units).
"""

from __future__ import annotations

import json
import math
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from limbtorch.cameras import CameraRig
from limbtorch.io._atomic import atomic_file

__all__ = [
    "UNITS",
    "read_calibration",
    "write_calibration",
    "read_limbtorch_json",
    "read_opencv_cameras",
    "read_easymocap",
    "read_middlebury_par",
    "read_filestorage",
]

PathLike = str | Path
ImageSize = Sequence[int] | Sequence[Sequence[int]] | Callable[[tuple[str, ...]], Any] | None

UNITS: dict[str, float] = {"m": 1.0, "cm": 1e-2, "mm": 1e-3}
_FORMAT = "limbtorch-calibration"
_VERSION = 1
_ROT_TOL = 1e-4  # ||R^T R - I|| and |det R - 1| above this: not a rotation
_RODRIGUES_AGREE_RAD = 1e-3  # a Rodrigues vector and a matrix in one file must agree this closely

# Per-camera OpenCV keys, in order of preference.
_K_KEYS = ("CameraMatrix", "K", "camera_matrix", "cameraMatrix", "intrinsic_matrix")
_DIST_KEYS = ("DistortionCoeffs", "dist", "distortion_coefficients", "dist_coeffs", "distCoeffs", "D")
_RVEC_KEYS = ("Rotation", "RotationVectors", "rvec", "rvecs", "R")
_RMAT_KEYS = ("RotationMatrix", "Rot", "R", "Rotation")
_T_KEYS = ("Translation", "TranslationVectors", "T", "tvec", "tvecs", "t")
_SIZE_KEYS = ("image_size", "ImageSize", "imageSize")  # OpenCV writes cv::Size as (width, height)


# ---------------------------------------------------------------------------------------------- validation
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


# ---------------------------------------------------------------------------------------------- limbtorch JSON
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


# ---------------------------------------------------------------------------------------------- OpenCV FileStorage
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
    return _build_rig(where, cams, image_size)


# ---------------------------------------------------------------------------------------------- EasyMocap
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


# ---------------------------------------------------------------------------------------------- Middlebury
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
    return _build_rig(path, cams, image_size)


# ---------------------------------------------------------------------------------------------- dispatch
def read_calibration(path_or_paths: PathLike | Sequence[PathLike], *, units: str | None = None,
                     image_size: ImageSize = None) -> CameraRig:
    """Read a calibration in any supported format, dispatching on what ``path_or_paths`` is.

    - ``*.json``: limbtorch JSON (its own ``units`` field; ``units`` must agree when given).
    - ``*_par.txt``: Middlebury (``image_size`` default (480, 640)).
    - a folder with ``intri.yml`` + ``extri.yml``, or ``intri.yml`` itself: EasyMocap.
    - a folder with ``calibration.json`` or ``calibration.{yml,yaml,xml}``: that file.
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
        for name in ("calibration.json", "calibration.yml", "calibration.yaml", "calibration.xml"):
            if (path / name).is_file():
                return read_calibration(path / name, units=units, image_size=image_size)
        raise FileNotFoundError(f"{path}: no calibration found (calibration.json/.yml/.xml or intri.yml+extri.yml)")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: calibration file not found")
    suffix = path.suffix.lower()
    if suffix == ".json":
        rig = read_limbtorch_json(path, image_size=image_size)
        if units is not None:
            _scale(units, path)
            file_units = json.loads(path.read_text()).get("units", "m")
            if file_units != units:
                raise ValueError(f"{path}: units: the file says {file_units!r}, the call says {units!r}")
        return rig
    if path.name.endswith("_par.txt"):
        return read_middlebury_par(path, (480, 640) if image_size is None else image_size, units=units)
    if path.name in ("intri.yml", "intri.yaml"):
        return read_easymocap(path, path.parent / f"extri{path.suffix}", units=units, image_size=image_size)
    if suffix in (".xml", ".yml", ".yaml"):
        if "names" in read_filestorage(path):  # EasyMocap-style keys, intrinsics and extrinsics in one file
            return read_easymocap(path, path, units=units, image_size=image_size)
        return read_opencv_cameras([path], units=units, image_size=image_size)
    raise ValueError(f"{path}: format: unknown calibration format (expected .json, .xml, .yml, intri.yml or "
                     "*_par.txt)")
