"""``joints.npz``: 3D joint positions of a capture (names (J,), positions (T, J, 3) metres, NaN = missing, fps)."""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from limbtorch._check import check_positive
from limbtorch.io._atomic import atomic_file

__all__ = ["read_joints", "write_joints"]


def read_joints(path: str | Path) -> tuple[tuple[str, ...], Tensor, float | None]:
    """Read a joints file.

    Args:
        path: ``.npz`` with ``names`` (J,) strings, ``positions`` (T, J, 3) metres (NaN = missing) and an
            optional scalar ``fps``. Read without pickle.

    Returns:
        names (J names), positions (T, J, 3) float64 on the CPU, fps (None when absent).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: joints file not found")
    try:
        npz = np.load(path, allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):  # a .npy array
            raise ValueError("a single array, not an archive of names and positions")
        with npz:
            data = {k: npz[k] for k in npz.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise ValueError(f"{path}: not a readable .npz joints file ({err})") from err
    for key in ("names", "positions"):
        if key not in data:
            raise ValueError(f"{path}: missing field {key}")
    names, pos = data["names"], data["positions"]
    if names.ndim != 1 or names.dtype.kind not in "US":
        raise ValueError(f"{path}: names: expected (J,) strings, got shape {names.shape} dtype {names.dtype}")
    if pos.ndim != 3 or pos.shape[1:] != (names.shape[0], 3) or pos.dtype.kind not in "fiu":
        raise ValueError(f"{path}: positions: expected (T, J={names.shape[0]}, 3) numbers, got shape {pos.shape} "
                         f"dtype {pos.dtype}")
    if np.isinf(pos).any():
        raise ValueError(f"{path}: positions: expected finite values or NaN (missing), got inf")
    fps = None
    if "fps" in data:
        if data["fps"].size != 1 or data["fps"].dtype.kind not in "fiu" or not np.isfinite(data["fps"]).all() \
                or float(data["fps"]) <= 0:  # a string, complex or bool fps is no frame rate
            raise ValueError(f"{path}: fps: expected one positive number, got {data['fps']!r}")
        fps = float(data["fps"])
    names_t = tuple(n.decode() if isinstance(n, bytes) else str(n) for n in names.tolist())  # b"neck" -> neck
    if len(set(names_t)) != len(names_t):
        raise ValueError(f"{path}: names: expected distinct joint names, got {names_t}")
    return names_t, torch.from_numpy(pos.astype(np.float64)), fps


def write_joints(path: str | Path, names: Sequence[str], positions: Tensor, fps: float | None = None) -> Path:
    """Write ``names`` (J,), ``positions`` (T, J, 3) metres and ``fps`` (if given) to a ``.npz`` (no pickle)."""
    if isinstance(names, str) or not all(isinstance(n, str) and n for n in names):
        raise TypeError(f"names: expected a sequence of non-empty joint-name strings, got {names!r:.60}")
    if len(set(names)) != len(names):
        raise ValueError(f"names: expected distinct joint names, got {tuple(names)}")
    pos = positions.detach().cpu().double().numpy() if isinstance(positions, Tensor) else np.asarray(positions)
    if pos.dtype.kind not in "fiu":
        raise TypeError(f"positions: expected numbers, got dtype {pos.dtype}")
    if pos.ndim != 3 or pos.shape[1:] != (len(names), 3):
        raise ValueError(f"positions: expected shape (T, J={len(names)}, 3), got {pos.shape}")
    if np.isinf(pos).any():
        raise ValueError("positions: expected finite values or NaN (missing), got inf")
    arrays = {"names": np.asarray(list(names), dtype=str), "positions": pos.astype(np.float64)}
    if fps is not None:
        check_positive(fps, "fps", "a positive frame rate")
        arrays["fps"] = np.asarray(float(fps))
    path = Path(path)
    with atomic_file(path, suffix=".npz") as tmp:  # np.savez would append .npz to any other name
        np.savez(tmp, **arrays)
    return path
