"""Proposals out to other tools: the best proposals' limb end points as joints, written as TRC (OpenSim), per-frame
JSON in EasyMocap's ``keypoints3d`` form, or C3D (through the ``c3d`` package: ``pip install "limbtorch[export]"``).

A limb's best proposal gives its centre and axis; with the limb's length (the detector's median training length,
``Detector.limb_lengths``) its proximal and distal joints are ``centre -/+ length / 2 * axis``. A joint two limbs
share (the elbow: upper arm's distal, lower arm's proximal) is the mean of the estimates that exist. Every format
covers the frame numbers from the first proposed to the last; a frame or joint without a valid proposal is written
as missing (TRC: NaN; JSON: ``null`` coordinates with confidence 0; C3D: residual -1), never as zeros.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from limbtorch import body
from limbtorch.io._atomic import atomic_file, ordinary_mode

__all__ = ["EXPORT_FORMATS", "ExportJoints", "export_proposals", "joints_from_proposals", "read_proposals",
           "write_c3d", "write_keypoints3d", "write_trc"]

EXPORT_FORMATS = ("trc", "json", "c3d")
_FIELDS = ("position", "axis", "log_ratio", "valid", "frames", "limbs")


@dataclass(frozen=True)
class ExportJoints:
    """Joints to write, one row per frame number from the first to the last.

    names: J joint names (``limbtorch.body.JOINT_NAMES`` order). positions: (T, J, 3) float64, world frame,
    metres, NaN where missing. frames: (T,) int64 consecutive frame numbers. fps: frames per second.
    """

    names: tuple[str, ...]
    positions: np.ndarray
    frames: np.ndarray
    fps: float


def read_proposals(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a proposals file written by ``limbtorch propose`` (position, axis, log_ratio, valid, frames,
    limbs, and where recorded limb_length_m and fps). ValueError naming the file and what is missing."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such proposals file")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: not a readable proposals .npz ({err})") from err
    missing = [f for f in _FIELDS if f not in arrays]
    if missing:
        raise ValueError(f"{path}: not a limbtorch proposals file (missing {missing})")
    return arrays


def joints_from_proposals(position: np.ndarray, axis: np.ndarray, valid: np.ndarray, frames: np.ndarray,
                          limbs: tuple[str, ...] | list[str], lengths: np.ndarray, fps: float) -> ExportJoints:
    """Joints from the best proposal of each limb (module docstring).

    Args:
        position: (B, L, K, 3) limb centres, metres (proposals sorted best first).
        axis: (B, L, K, 3) unit axes, proximal -> distal.
        valid: (B, L, K) bool.
        frames: (B,) frame numbers, increasing.
        limbs: L limb names (``limbtorch.body.LIMB_NAMES``).
        lengths: (L,) limb lengths, metres.
        fps: frames per second, > 0.
    """
    position, axis, valid = np.asarray(position, np.float64), np.asarray(axis, np.float64), np.asarray(valid, bool)
    frames, lengths = np.asarray(frames, np.int64), np.asarray(lengths, np.float64)
    if position.ndim != 4 or axis.shape != position.shape or valid.shape != position.shape[:3]:
        raise ValueError(f"position, axis, valid: expected (B, L, K, 3), (B, L, K, 3), (B, L, K), got "
                         f"{position.shape}, {axis.shape}, {valid.shape}")
    b, n_limbs = position.shape[:2]
    if b == 0 or position.shape[2] == 0:
        raise ValueError(f"position: expected at least one frame and proposal, got {position.shape}")
    if frames.shape != (b,) or (b > 1 and not bool((np.diff(frames) > 0).all())):
        raise ValueError(f"frames: expected {b} increasing frame numbers, got {frames.tolist()[:8]}")
    if len(limbs) != n_limbs or lengths.shape != (n_limbs,) or not bool((lengths > 0).all()):
        raise ValueError(f"limbs, lengths: expected {n_limbs} limb names and positive lengths, got {list(limbs)}, "
                         f"{lengths.tolist()}")
    if not (isinstance(fps, (int, float)) and np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected a positive frame rate, got {fps!r}")
    names = tuple(n for n in body.JOINT_NAMES if any(n in (body.limb(lb).proximal, body.limb(lb).distal)
                                                     for lb in limbs))
    total = np.zeros((b, len(names), 3))
    count = np.zeros((b, len(names), 1))
    for i, name in enumerate(limbs):
        lb = body.limb(str(name))
        best = np.where(valid[:, i, 0, None], position[:, i, 0], np.nan)  # (B, 3)
        half = 0.5 * lengths[i] * axis[:, i, 0]
        for joint, end in ((lb.proximal, best - half), (lb.distal, best + half)):
            ok = np.isfinite(end).all(-1, keepdims=True)
            total[:, names.index(joint)] += np.where(ok, end, 0.0)
            count[:, names.index(joint)] += ok
    joints = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    if not np.isfinite(joints).any():
        warnings.warn("proposals: no frame has a valid proposal; every joint is written as missing", stacklevel=2)
    span = np.arange(frames[0], frames[-1] + 1, dtype=np.int64)
    out = np.full((span.size, len(names), 3), np.nan)
    out[frames - span[0]] = joints
    return ExportJoints(names, out, span, float(fps))


def write_trc(path: str | Path, joints: ExportJoints, *, up: str = "y") -> Path:
    """OpenSim TRC (``PathFileType 4``, units m), one marker per joint, missing values as NaN, atomically.

    Args:
        path: the ``.trc`` file.
        joints: what to write.
        up: "y" for OpenSim (the z-up world turned so: X = world y, Y = world z, Z = world x, as Pose2Sim's
            ``trc_Zup_to_Yup``), or "z" to keep the world axes.
    """
    path = Path(path)
    xyz = _oriented(joints.positions, up)
    t, j = xyz.shape[:2]
    fps = f"{joints.fps:g}"
    first = int(joints.frames[0]) + 1
    lines = [f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
             "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
             f"{fps}\t{fps}\t{t}\t{j}\tm\t{fps}\t{first}\t{t}",
             "Frame#\tTime\t" + "\t\t\t".join(joints.names) + "\t\t",
             "\t\t" + "\t".join(f"X{k + 1}\tY{k + 1}\tZ{k + 1}" for k in range(j))]
    for row, number in enumerate(joints.frames):
        values = "\t".join("NaN" if not np.isfinite(v) else f"{v:.6f}" for v in xyz[row].ravel())
        lines.append(f"{int(number) + 1}\t{number / joints.fps:.6f}\t{values}")
    with atomic_file(path, suffix=".trc") as tmp:
        Path(tmp).write_text("\n".join(lines) + "\n")
    return path


def write_keypoints3d(folder: str | Path, joints: ExportJoints) -> Path:
    """One JSON file per frame, ``<folder>/<frame:06d>.json``, in EasyMocap's keypoints3d form: a list with one
    person ``{"id": 0, "keypoints3d": [[x, y, z, confidence], ...]}`` over every ``limbtorch.body.JOINT_NAMES``
    entry (world frame, metres; confidence 1 where estimated, 0 with null coordinates where not), or an empty
    list for a frame without any valid proposal. The folder is written whole into a temporary folder and renamed
    (it must not exist yet)."""
    folder = Path(folder)
    if folder.exists():
        raise FileExistsError(f"{folder}: already exists (the JSON export writes a new folder)")
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".partial", dir=folder.parent))
    try:
        os.chmod(tmp, ordinary_mode(folder=True))
        index = [joints.names.index(n) if n in joints.names else -1 for n in body.JOINT_NAMES]
        for row, number in enumerate(joints.frames):
            frame = joints.positions[row]
            people = []
            if np.isfinite(frame).all(-1).any():
                points = [[*(float(v) for v in frame[i]), 1.0] if i >= 0 and np.isfinite(frame[i]).all()
                          else [None, None, None, 0.0] for i in index]
                people = [{"id": 0, "keypoints3d": points}]
            out = tmp / f"{int(number):06d}.json"
            out.write_text(json.dumps(people))
            os.chmod(out, ordinary_mode())
        os.replace(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def write_c3d(path: str | Path, joints: ExportJoints, *, up: str = "z") -> Path:
    """C3D through the ``c3d`` package (``pip install "limbtorch[export]"``): one point per joint, millimetres,
    first frame = the first frame number + 1, missing points with residual -1, atomically.

    Args:
        path: the ``.c3d`` file.
        joints: what to write.
        up: "z" (the world axes, C3D's usual z-up) or "y" (as ``write_trc``).
    """
    try:
        import c3d
    except ImportError as err:
        raise ValueError('format: C3D export needs the c3d package: pip install "limbtorch[export]"') from err
    path = Path(path)
    xyz = _oriented(joints.positions, up) * 1000.0  # (T, J, 3) mm
    writer = c3d.Writer(point_rate=float(joints.fps), point_units="mm  ")
    frames = []
    for row in range(xyz.shape[0]):
        points = np.zeros((xyz.shape[1], 5), np.float32)
        ok = np.isfinite(xyz[row]).all(-1)
        points[ok, :3] = xyz[row, ok]
        points[~ok, 3] = -1.0  # C3D's missing point
        frames.append((points, np.zeros((0, 0), np.float32)))
    writer.add_frames(frames)
    writer.set_point_labels(list(joints.names))
    writer.set_start_frame(int(joints.frames[0]) + 1)
    with atomic_file(path, suffix=".c3d") as tmp, open(tmp, "wb") as handle:
        writer.write(handle)
    return path


def export_proposals(proposals: str | Path, out: str | Path, *, format: str | None = None,
                     fps: float | None = None, lengths: np.ndarray | None = None, up: str | None = None) -> Path:
    """Write a proposals file's best proposals as joints in ``format`` (default: from ``out``'s suffix: .trc,
    .c3d, else a JSON folder).

    Args:
        proposals: a ``limbtorch propose`` output (.npz).
        out: the file (trc, c3d) or new folder (json) to write.
        format: one of ``EXPORT_FORMATS``.
        fps: frames per second; default the file's (recorded from the capture), else ValueError.
        lengths: (L,) limb lengths, metres; default the file's ``limb_length_m`` (the detector's).
        up: the output's up axis, "y" or "z" (defaults: TRC "y" for OpenSim, C3D "z"; JSON keeps the world).
    """
    if format is None:
        suffix = Path(out).suffix.lower()
        format = {".trc": "trc", ".c3d": "c3d"}.get(suffix, "json")
    if format not in EXPORT_FORMATS:
        raise ValueError(f"format: expected one of {EXPORT_FORMATS}, got {format!r}")
    if up is not None and format == "json":
        raise ValueError("up: the JSON export keeps the world axes; up applies to trc and c3d")
    arrays = read_proposals(proposals)
    if fps is None:
        fps = float(arrays["fps"]) if "fps" in arrays and np.isfinite(arrays["fps"]) else None
        if fps is None:
            raise ValueError(f"fps: {proposals} records no frame rate (its capture had none); pass fps= (--fps)")
    if lengths is None:
        if "limb_length_m" not in arrays:
            raise ValueError(f"lengths: {proposals} records no limb lengths (written by an older limbtorch); "
                             "pass lengths= or propose again")
        lengths = arrays["limb_length_m"]
    joints = joints_from_proposals(arrays["position"], arrays["axis"], arrays["valid"], arrays["frames"],
                                   [str(n) for n in arrays["limbs"]], lengths, fps)
    if format == "trc":
        return write_trc(out, joints, up=up or "y")
    if format == "c3d":
        return write_c3d(out, joints, up=up or "z")
    return write_keypoints3d(out, joints)


def _oriented(xyz: np.ndarray, up: str) -> np.ndarray:
    """(T, J, 3) in the output axes: "z" keeps the world's, "y" maps world (x, y, z) to (y, z, x)."""
    if up == "z":
        return xyz
    if up == "y":
        return xyz[..., [1, 2, 0]]
    raise ValueError(f"up: expected 'y' or 'z', got {up!r}")
