"""``propose_captures``: proposals for many capture folders, one resumable, atomically written ``.npz`` per capture
(``propose_to_file``'s format); a capture that fails is reported and skipped, the others finish. In this process,
or sharded over a Ray cluster (``ray=``; ``limbtorch.runner._ray``)."""

from __future__ import annotations

import hashlib
import json
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from limbtorch._check import check_count
from limbtorch.detector import Detector
from limbtorch.runner.results import _FAILURES, CaptureResult, RunSummary, _failure, _Reporter
from limbtorch.runner.single import CHUNK_FRAMES, _open_checked, content_key, propose_to_file

__all__ = ["output_paths", "propose_captures"]


def output_paths(captures: Sequence[str | Path], out_dir: str | Path) -> list[Path]:
    """``out_dir/<capture folder name>.npz`` per capture, in order; a name taken before gets ``-2``, ``-3``, ...
    ValueError for a capture given twice or an ``out_dir`` that is a file."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"out_dir: {out_dir} is a file; expected a folder for one proposals file per capture")
    seen: set[Path] = set()
    taken: set[str] = set()
    out = []
    for cap in captures:
        resolved = Path(cap).resolve()
        if resolved in seen:
            raise ValueError(f"captures: {cap} given twice")
        seen.add(resolved)
        stem = resolved.name or "capture"
        name, n = stem, 1
        while name in taken:
            n += 1
            name = f"{stem}-{n}"
        taken.add(name)
        out.append(out_dir / f"{name}.npz")
    return out


def propose_captures(detector: Detector | str | Path, captures: Sequence[str | Path],
                     outputs: str | Path | Sequence[str | Path], *, frames: str | Sequence[int] | None = None,
                     ray: bool | str = False, workers: int | None = None, progress: bool = True,
                     chunk_frames: int = CHUNK_FRAMES) -> RunSummary:
    """Proposals for every capture folder, one ``.npz`` per capture (the format of ``propose_to_file``).

    Args:
        detector: a ``Detector`` or its model file.
        captures: capture folders (``Capture.open``), of the model's cameras.
        outputs: a folder (each capture writes ``<folder name>.npz`` there: ``output_paths``), or one file per
            capture.
        frames: the same selection in every capture: ``--frames`` text (``"a:b"``, ``"i,j,k"``), frame numbers,
            or None for every frame.
        ray: False (this process); True (Ray: the cluster this process is connected to, else a new local one);
            or a cluster address (``"auto"``, ``"host:6379"``, ``"ray://host:10001"``).
        workers: Ray workers (one CPU each); default every CPU of the cluster.
        progress: an overall bar, one line per capture (failures on stderr) and the summary line.
        chunk_frames: frames per chunk: the resumable unit and one Ray task (``CHUNK_FRAMES`` by default).

    Returns:
        ``RunSummary``: per capture its output, frames and seconds, or the error that skipped it.
    """
    t0 = time.perf_counter()
    captures = _as_paths(captures, "captures")
    outs = output_paths(captures, outputs) if isinstance(outputs, (str, Path)) else _as_paths(outputs, "outputs")
    if len(outs) != len(captures):
        raise ValueError(f"outputs: expected one file per capture ({len(captures)}), got {len(outs)}")
    if not isinstance(chunk_frames, int) or isinstance(chunk_frames, bool) or chunk_frames < 1:
        raise ValueError(f"chunk_frames: expected a positive int, got {chunk_frames!r}")
    if not isinstance(ray, (bool, str)):
        raise TypeError(f"ray: expected False, True or a cluster address, got {type(ray).__name__}")
    if workers is not None:
        check_count(workers, "workers")
    frames_text = _frames_text(frames)
    _check_outputs(outs, captures, detector)
    if ray is not False:
        from limbtorch.runner import _ray

        _ray.import_ray()  # ImportError naming the install command, before any work
    det, model, key_bytes = _model_bytes(detector)
    key = hashlib.sha256(key_bytes)  # the model hashed once; content_key adds each capture's files
    report = _Reporter(len(captures), progress)
    try:
        if ray is False:
            results = _run_local(det, key, captures, outs, frames_text, chunk_frames, report)
        else:
            results = _ray.run(det, model, key, list(zip(captures, outs, strict=True)), frames_text, chunk_frames,
                               report, address=None if ray is True else ray, workers=workers)
    finally:
        report.close()
    summary = RunSummary(tuple(results), time.perf_counter() - t0)
    if progress:
        print(f"propose: {summary.line()}")
    return summary


def _as_paths(paths: object, name: str) -> list[Path]:
    if isinstance(paths, (str, Path)) or not isinstance(paths, Sequence):
        raise TypeError(f"{name}: expected a sequence of folder or file paths, got {type(paths).__name__}")
    bad = [p for p in paths if not isinstance(p, (str, Path))]
    if bad:
        raise TypeError(f"{name}: expected paths (str or Path), got {type(bad[0]).__name__}")
    if not paths:
        raise ValueError(f"{name}: expected at least one, got none")
    return [Path(p) for p in paths]


def _frames_text(frames: object) -> str | None:
    """``frames`` as ``--frames`` text: None and text as they are, a sequence of frame numbers as ``"i,j,k"``."""
    if frames is None or isinstance(frames, str):
        return frames
    if isinstance(frames, Sequence) and all(isinstance(n, int) and not isinstance(n, bool) for n in frames):
        if not frames:
            raise ValueError("frames: expected at least one frame number, got none")
        return ",".join(map(str, frames))
    raise TypeError(f"frames: expected None, --frames text ('a:b') or a sequence of frame numbers, got {frames!r}")


def _check_outputs(outs: list[Path], captures: list[Path], detector: object) -> None:
    """Outputs must not be the model file, a folder, or inside a capture folder (they would replace an input)."""
    model = Path(detector).resolve() if isinstance(detector, (str, Path)) else None
    roots = [c.resolve() for c in captures]
    for out in outs:
        target = out.resolve()
        if target == model:
            raise ValueError(f"outputs: {out} is the model file; write the proposals elsewhere")
        inside = next((c for c, r in zip(captures, roots, strict=True) if r == target or r in target.parents), None)
        if inside is not None:
            raise ValueError(f"outputs: {out} lies inside the capture {inside}; write the proposals elsewhere")
        if out.is_dir():
            raise ValueError(f"outputs: {out} is a folder; expected a file name")


def _model_bytes(detector: object) -> tuple[Detector, bytes, bytes]:
    """The detector, its model file's bytes (what Ray workers load) and the bytes its results are keyed by
    (``content_key``): the file's own for a model file, a digest of the tensors and settings for a ``Detector``
    (safetensors writes its metadata in no fixed order, so two saves of one model differ byte for byte)."""
    if isinstance(detector, Detector):
        with tempfile.TemporaryDirectory() as tmp:
            detector.save(Path(tmp) / "model.safetensors")
            data = (Path(tmp) / "model.safetensors").read_bytes()
        return detector, data, _canonical_digest(data)
    if not isinstance(detector, (str, Path)):
        raise TypeError(f"detector: expected a Detector or a model file path, got {type(detector).__name__}")
    data = Path(detector).read_bytes()
    return Detector.load(detector), data, data


def _canonical_digest(data: bytes) -> bytes:
    """SHA-256 of a safetensors file's content whatever its layout: metadata by key, tensors by name."""
    size = int.from_bytes(data[:8], "little")
    header = json.loads(data[8 : 8 + size])
    digest = hashlib.sha256(json.dumps(header.pop("__metadata__", {}), sort_keys=True).encode())
    for name in sorted(header):
        begin, end = header[name]["data_offsets"]
        digest.update(f"{name}:{header[name]['dtype']}:{header[name]['shape']}\n".encode())
        digest.update(data[8 + size + begin : 8 + size + end])
    return digest.digest()


def _run_local(det: Detector, key: Any, captures: list[Path], outs: list[Path], frames: str | None,
               chunk_frames: int, report: _Reporter) -> list[CaptureResult]:
    """Every capture in turn, in this process."""
    results = []
    for capture, out in zip(captures, outs, strict=True):
        t0 = time.perf_counter()
        try:
            cap, positions, for_capture = _open_checked(det, capture, frames)
            propose_to_file(for_capture, cap, positions, out, model_id=content_key(key, capture), progress=False,
                            chunk_frames=chunk_frames, on_chunk=report.chunk)
        except _FAILURES as err:
            results.append(report.done(CaptureResult(capture, out, 0, time.perf_counter() - t0, _failure(err))))
            continue
        results.append(report.done(CaptureResult(capture, out, len(positions), time.perf_counter() - t0)))
    return results
