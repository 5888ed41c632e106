"""Sub-commands of the detector: ``demo``, ``fit``, ``propose``, ``evaluate``."""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from limbtorch import synthetic
from limbtorch.capture import Capture
from limbtorch.detector import Detector
from limbtorch.io import atomic_file
from limbtorch.metrics import evaluate_capture, format_table
from limbtorch.models import DetectorConfig
from limbtorch.viz import draw_proposals, eigen_figure, mosaic, write_png

__all__ = ["parse_frames", "propose_to_file", "register"]

_CHUNK_FRAMES = 10  # frames per resumable chunk of `limbtorch propose`


def parse_frames(text: str | None, length: int) -> list[int]:
    """``"a:b"`` / ``"a:b:s"`` / ``"i,j,k"`` / None (all) -> frame indices within ``length``."""
    if text is None:
        return list(range(length))
    try:
        if ":" in text:
            parts = [int(p) if p else None for p in text.split(":")]
            bounds = [b for b in parts[:2] if b is not None]
            if len(parts) > 3 or any(not 0 <= b <= length for b in bounds) or (len(parts) == 3 and parts[2] == 0):
                raise ValueError
            frames = list(range(length))[slice(*parts)]
        else:
            frames = [int(p) for p in text.split(",")]
    except ValueError as err:
        raise ValueError(f"--frames: expected 'a:b', 'a:b:s' or 'i,j,k' within the capture's {length} frames, "
                         f"got {text!r}") from err
    bad = [f for f in frames if not 0 <= f < length]
    if bad:
        raise ValueError(f"--frames: {bad} out of range for {length} frames")
    if not frames:
        raise ValueError(f"--frames: {text!r} selects none of the capture's {length} frames")
    return frames


def _check_output_file(path: str) -> Path:
    """An output file path, checked before any work: not a folder, and its folder creatable."""
    out = Path(path)
    if out.is_dir():
        raise ValueError(f"--output: {out} is a folder; expected a file name")
    parent = next((p for p in out.absolute().parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise ValueError(f"--output: {parent} is a file, so {out} cannot be created")
    return out


def _check_same_cameras(detector: Detector, capture: Capture) -> None:
    """The capture's cameras must be the model's: its boxes and appearance are tied to that calibration."""
    a, b = detector.rig.to("cpu", torch.float64), capture.rig.to("cpu", torch.float64)
    same = a.names == b.names and a.sizes == b.sizes and a.dist.shape == b.dist.shape and all(
        torch.allclose(getattr(a, f), getattr(b, f), rtol=1e-6, atol=1e-9) for f in ("K", "dist", "R", "t"))
    if not same:
        raise ValueError(f"capture: its cameras differ from the model's (names {b.names} vs {a.names}, or their "
                         "calibration); propose and evaluate on captures of the cameras the model was fitted on")


def _open_capture(path: str) -> Capture:

    return Capture.open(path)


def _save_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_file(path, suffix=".npz") as tmp:  # np.savez would append .npz to any other name
        np.savez(tmp, **arrays)


def propose_to_file(detector: Detector, capture: Capture, frames: list[int], out: Path, *, model_id: str,
                    progress: bool = True) -> Path:
    """Propose on ``frames`` into ``out`` (.npz), resumably: finished chunks wait in ``out.parts/`` until the
    whole file is written atomically, so an interrupted run loses nothing and never leaves a partial ``out``.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = out.with_name(out.name + ".parts")
    parts.mkdir(exist_ok=True)
    job = hashlib.sha256(json.dumps({"model": model_id, "frames": frames}).encode()).hexdigest()[:16]
    fields = ("position", "axis", "rotation", "log_ratio", "train_index", "valid")
    chunks = [frames[i : i + _CHUNK_FRAMES] for i in range(0, len(frames), _CHUNK_FRAMES)]
    for c, chunk in enumerate(tqdm(chunks, desc="propose", disable=not progress, unit="chunk")):
        part = parts / f"{job}-{c:06d}.npz"
        if part.exists():
            continue
        props = detector.propose(capture.frames(chunk))
        _save_npz_atomic(part, {f: getattr(props, f).cpu().numpy() for f in fields})
    loaded = [np.load(parts / f"{job}-{c:06d}.npz") for c in range(len(chunks))]
    arrays = {f: np.concatenate([p[f] for p in loaded]) for f in fields}
    arrays["frames"] = np.asarray(frames, dtype=np.int64)
    arrays["limbs"] = np.asarray(detector.limbs)
    _save_npz_atomic(out, arrays)
    shutil.rmtree(parts)
    return out


def _cmd_fit(args: argparse.Namespace) -> int:

    _check_output_file(args.output)
    cap = _open_capture(args.capture)
    frames = parse_frames(args.frames, len(cap))
    det = Detector.fit(cap, frames, DetectorConfig(seed=args.seed))
    det.save(args.output)
    print(f"wrote {args.output}: {det}")
    return 0


def _cmd_propose(args: argparse.Namespace) -> int:

    _check_output_file(args.output)
    det = Detector.load(args.model)
    cap = _open_capture(args.capture)
    _check_same_cameras(det, cap)
    frames = parse_frames(args.frames, len(cap))
    stat = Path(args.model).stat()
    model_id = f"{Path(args.model).resolve()}:{stat.st_size}:{stat.st_mtime_ns}:{Path(args.capture).resolve()}"
    out = propose_to_file(det, cap, frames, Path(args.output), model_id=model_id)
    print(f"wrote {out}: {len(frames)} frames x {len(det.limbs)} limbs x top-{det.config.top_k}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:

    det = Detector.load(args.model)
    cap = _open_capture(args.capture)
    _check_same_cameras(det, cap)
    _, scores = evaluate_capture(det, cap, parse_frames(args.frames, len(cap)))
    print(format_table(scores))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--output: {out} is a file; expected a folder for the pictures")
    if (out / "model.safetensors").is_dir() or (out / "scores.json").is_dir():
        raise ValueError(f"--output: {out} holds a folder named model.safetensors or scores.json")
    t0 = time.perf_counter()
    cap = synthetic.make_capture(frames=args.frames, views=4, seed=args.seed)
    n_train = int(round(args.frames * 5 / 6))
    print(f"built-in capture: {len(cap)} frames x {cap.rig.num_views} views ({time.perf_counter() - t0:.1f} s)")
    det = Detector.fit(cap, range(n_train), DetectorConfig(seed=args.seed))
    print(f"fitted on frames 0-{n_train - 1}: {det} ({time.perf_counter() - t0:.1f} s)")
    test = list(range(n_train, len(cap)))
    props, scores = evaluate_capture(det, cap, test)
    print(f"proposals for frames {test[0]}-{test[-1]} ({time.perf_counter() - t0:.1f} s); "
          "each cell strict / left-right tolerant:")
    print(format_table(scores))
    for i in (0, len(test) // 2):
        frame = cap.frames(test[i])
        views = draw_proposals(frame, cap.rig, props[i], top=3)
        write_png(out / f"proposals_frame{test[i]:04d}.png", mosaic(views))
    size = det.config.crop_size_px
    channels = 1 if det.config.grey else 3
    fig = eigen_figure(dict(zip(det.limbs, det.models.appearance, strict=True)), cap.rig.num_views, channels, size)
    write_png(out / "eigen_images.png", fig)
    det.save(out / "model.safetensors")
    (out / "scores.json").write_text(json.dumps(scores.as_dict(), indent=2))
    print(f"wrote overlays, eigen images, model and scores to {out}/ ({time.perf_counter() - t0:.1f} s)")
    return 0


def register(subparsers: Any) -> None:
    """Add ``demo``, ``fit``, ``propose`` and ``evaluate`` to the ``limbtorch`` command."""
    p = subparsers.add_parser("demo", help="make the built-in capture, fit, propose, print the table, draw")
    p.add_argument("--output", "-o", default="limbtorch-demo", help="folder for the pictures (./limbtorch-demo)")
    p.add_argument("--frames", type=int, default=600, help="frames of the built-in capture (5/6 train, 1/6 test)")
    p.add_argument("--seed", type=int, default=0, help="subject and search seed")
    p.set_defaults(func=_cmd_demo)

    p = subparsers.add_parser("fit", help="fit a detector on a capture folder with joints")
    p.add_argument("capture", help="capture folder")
    p.add_argument("--output", "-o", required=True, help="model file (.safetensors)")
    p.add_argument("--frames", help="training frames, 'a:b' (default all)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_fit)

    p = subparsers.add_parser("propose", help="write proposals for a capture (resumable)")
    p.add_argument("model", help="model file")
    p.add_argument("capture", help="capture folder")
    p.add_argument("--output", "-o", required=True, help="proposals file (.npz)")
    p.add_argument("--frames", help="frames, 'a:b' (default all)")
    p.set_defaults(func=_cmd_propose)

    p = subparsers.add_parser("evaluate", help="per-limb accuracy table on a capture with joints")
    p.add_argument("model", help="model file")
    p.add_argument("capture", help="capture folder")
    p.add_argument("--frames", help="frames, 'a:b' (default all)")
    p.set_defaults(func=_cmd_evaluate)
