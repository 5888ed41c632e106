"""One capture's resumable run: frame selection (``parse_frames``), what a resumed run depends on
(``content_key``), the cameras check, and ``propose_to_file``: chunks of ``CHUNK_FRAMES`` frames kept in
``<out>.parts/`` until the whole file is written atomically. The batch runner and the Ray backend share these
steps (``_plan``, ``_save_chunk``, ``_assemble``), so their files are written the same way.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from limbtorch.cameras import CameraRig
from limbtorch.capture import Capture
from limbtorch.detector import Detector
from limbtorch.io import atomic_file
from limbtorch.training import fit_background

__all__ = ["CHUNK_FRAMES", "content_key", "detector_for", "parse_frames", "propose_to_file", "same_cameras"]

CHUNK_FRAMES = 10  # frames per resumable chunk (and per Ray task): what an interruption can lose
_FIELDS = ("position", "axis", "rotation", "log_ratio", "train_index", "valid")


def parse_frames(text: str | None, numbers: Sequence[int] | int) -> list[int]:
    """``--frames`` as positions into a capture whose frames carry ``numbers`` (``Capture.frame_numbers``, the
    numbers in the image file names; an int n stands for 0 .. n-1). ``"a:b"`` / ``"a:b:s"`` select the frame
    numbers in range(a, b, s), ``"i,j,k"`` those numbers, None every frame. A number inside the capture's span that
    it lacks (an image some camera is missing) is left out, with a warning naming it; one beyond the span, a step
    of 0 or nothing selected is a ValueError."""
    numbers = list(range(numbers)) if isinstance(numbers, int) else [int(n) for n in numbers]
    if text is None:
        return list(range(len(numbers)))
    first, last = min(numbers), max(numbers)
    expected = f"--frames: expected 'a:b', 'a:b:s' or 'i,j,k' of frame numbers {first}-{last}"
    try:
        if ":" in text:
            parts = [int(p) if p else None for p in text.split(":")]
            a, b = (first if parts[0] is None else parts[0]), (last + 1 if parts[1] is None else parts[1])
            step = 1 if len(parts) < 3 or parts[2] is None else parts[2]
            if len(parts) > 3 or step <= 0 or not first <= a <= last + 1 or not first <= b <= last + 1:
                raise ValueError
            wanted = list(range(a, b, step))
        else:
            wanted = [int(p) for p in text.split(",")]
    except ValueError as err:
        raise ValueError(f"{expected}, got {text!r}") from err
    beyond = [n for n in wanted if not first <= n <= last]
    if beyond:
        raise ValueError(f"--frames: {beyond[:5]} out of range: the capture's frames are numbered {first}-{last}")
    position = {n: i for i, n in enumerate(numbers)}
    lacking = [n for n in wanted if n not in position]
    if lacking:
        warnings.warn(f"--frames: the capture has no frame {', '.join(map(str, lacking[:10]))}"
                      f"{' ...' if len(lacking) > 10 else ''} (an image missing in some camera); left out",
                      stacklevel=2)
    frames = [position[n] for n in wanted if n in position]
    if not frames:
        raise ValueError(f"--frames: {text!r} selects none of the capture's frames (numbered {first}-{last})")
    return frames


def content_key(model: str | Path | bytes | Any, capture: str | Path) -> str:
    """What a resumed run depends on: the model file's content (SHA-256; a path, the file's bytes, or a
    ``hashlib.sha256()`` already fed them, so that a batch hashes a 100 MB model once) and every file of the
    capture folder (relative path, size, modification time)."""
    digest = hashlib.sha256()
    if isinstance(model, bytes):
        digest.update(model)
    elif hasattr(model, "copy") and hasattr(model, "update"):
        digest = model.copy()
    else:
        with open(model, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    capture = Path(capture)
    for path in sorted(p for p in capture.rglob("*") if p.is_file()):
        stat = path.stat()
        digest.update(f"{path.relative_to(capture)}:{stat.st_size}:{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def same_cameras(a: CameraRig, b: CameraRig) -> bool:
    """Whether two rigs are the same cameras: names, sizes and calibration (to 1e-6 relative)."""
    a, b = a.to("cpu", torch.float64), b.to("cpu", torch.float64)
    return a.names == b.names and a.sizes == b.sizes and a.dist.shape == b.dist.shape and all(
        torch.allclose(getattr(a, f), getattr(b, f), rtol=1e-6, atol=1e-9) for f in ("K", "dist", "R", "t"))


def detector_for(detector: Detector, capture: Capture) -> Detector:
    """The detector to run on ``capture``: itself on the cameras it was fitted on; on other cameras its
    view-relative models moved to them (``Detector.with_rig``) with a silhouette model fitted on the capture's own
    background frames (``training.fit_background``, as ``fit`` makes it). ValueError naming why when it cannot: a
    composite model (tied to the training cameras), or other cameras without background frames."""
    if same_cameras(detector.rig, capture.rig):
        return detector
    if detector.config.appearance != "views":
        raise ValueError(f"capture: its cameras differ from the model's (names {capture.rig.names} vs "
                         f"{detector.rig.names}, or their calibration), and this model's appearance='composite' "
                         "(the paper's, tied to the training cameras and their order); fit with appearance='views' "
                         "to propose on other cameras")
    if not capture.has_background:
        raise ValueError("capture: its cameras differ from the model's, and it has no background frames to fit "
                         "their silhouette model on (the model's is per camera pixel)")
    return detector.with_rig(capture.rig, fit_background(capture, detector.config))


@dataclass(frozen=True)
class _Plan:
    """One capture's job: its chunks (positions into the capture), their frame numbers and where they wait."""

    out: Path
    job: str
    chunks: list[list[int]]
    numbers: list[list[int]]  # numbers[c][i]: the frame number of chunks[c][i]
    fps: float | None  # the capture's frame rate, recorded in the file for exports

    @property
    def parts(self) -> Path:
        return self.out.with_name(self.out.name + ".parts")

    def part(self, c: int) -> Path:
        return self.parts / f"{self.job}-{c:06d}.npz"

    @property
    def frames(self) -> int:
        return sum(len(c) for c in self.chunks)


def _plan(capture: Capture, frames: list[int], out: Path, model_id: str, chunk_frames: int) -> _Plan:
    """Make ``<out>.parts/`` and drop the chunks of any other job there (other model, frames or capture files)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    numbers = capture.frame_numbers
    job = hashlib.sha256(json.dumps({"model": model_id, "frames": [numbers[i] for i in frames]}).encode()
                         ).hexdigest()[:16]
    chunks = [frames[i : i + chunk_frames] for i in range(0, len(frames), chunk_frames)]
    plan = _Plan(out, job, chunks, [[numbers[i] for i in chunk] for chunk in chunks], capture.fps)
    plan.parts.mkdir(exist_ok=True)
    for stale in plan.parts.iterdir():  # chunks of another job never resume
        if not stale.name.startswith(job):
            stale.unlink()
    return plan


def _save_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_file(path, suffix=".npz") as tmp:  # np.savez would append .npz to any other name
        np.savez(tmp, **arrays)


def _arrays(detector: Detector, capture: Capture, chunk: list[int]) -> dict[str, np.ndarray]:
    props = detector.propose(capture.frames(chunk))
    return {f: getattr(props, f).cpu().numpy() for f in _FIELDS}


def _open_checked(detector: Detector, capture: Path, frames: str | None
                  ) -> tuple[Capture, list[int], Detector]:
    """Open a capture folder and select ``frames`` (``--frames`` text): the capture, the frames' positions in it
    and the detector for its cameras (``detector_for``)."""
    cap = Capture.open(capture)
    positions = parse_frames(frames, cap.frame_numbers)
    return cap, positions, detector_for(detector, cap)


def _assemble(plan: _Plan, detector: Detector) -> Path:
    """Write ``plan.out`` atomically from its finished chunks (with the limbs, their lengths and the capture's frame
    rate where known, for exports), then remove them."""
    loaded = [np.load(plan.part(c)) for c in range(len(plan.chunks))]
    arrays = {f: np.concatenate([p[f] for p in loaded]) for f in _FIELDS}
    arrays["frames"] = np.asarray([n for chunk in plan.numbers for n in chunk], dtype=np.int64)  # files' numbers
    arrays["limbs"] = np.asarray(detector.limbs)
    arrays["limb_length_m"] = detector.limb_lengths.detach().cpu().double().numpy()
    if plan.fps is not None:
        arrays["fps"] = np.asarray(plan.fps, dtype=np.float64)
    _save_npz_atomic(plan.out, arrays)
    shutil.rmtree(plan.parts)
    return plan.out


def propose_to_file(detector: Detector, capture: Capture, frames: list[int], out: Path, *, model_id: str,
                    progress: bool = True, chunk_frames: int = CHUNK_FRAMES,
                    on_chunk: Callable[[int], None] | None = None) -> Path:
    """Propose on ``frames`` (positions in ``capture``) into ``out`` (.npz), resumably: finished chunks of
    ``chunk_frames`` frames wait in ``out.parts/`` until the whole file is written atomically, so an interrupted
    run loses nothing and never leaves a partial ``out``. Chunks resume only for the same ``model_id`` (what the
    results depend on: ``content_key``) and frames; others left there are removed. Its ``frames`` array holds each
    row's frame number (``Capture.frame_numbers``). ``on_chunk(n)`` is called after each chunk of n frames (resumed
    ones too).
    """
    plan = _plan(capture, frames, Path(out), model_id, chunk_frames)
    for c, chunk in enumerate(tqdm(plan.chunks, desc="propose", disable=not progress, unit="chunk")):
        if not plan.part(c).exists():
            _save_npz_atomic(plan.part(c), _arrays(detector, capture, chunk))
        if on_chunk is not None:
            on_chunk(len(chunk))
    return _assemble(plan, detector)
