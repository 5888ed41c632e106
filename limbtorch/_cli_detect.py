"""Sub-commands of the detector: ``demo``, ``fit``, ``propose``, ``evaluate``."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import time
import warnings
from collections.abc import Sequence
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


def _check_output_file(path: str) -> Path:
    """An output file path, checked before any work: not a folder, and its folder creatable."""
    out = Path(path)
    if out.is_dir():
        raise ValueError(f"--output: {out} is a folder; expected a file name")
    parent = next((p for p in out.absolute().parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise ValueError(f"--output: {parent} is a file, so {out} cannot be created")
    if parent is not None and not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"--output: {parent} is not writable, so {out} cannot be written")
    if out.exists() and not os.access(out, os.W_OK):
        raise ValueError(f"--output: {out} exists and is not writable")
    return out


def _check_not_an_input(out: Path, *, files: Sequence[str] = (), folders: Sequence[str] = ()) -> None:
    """Refuse an output that is one of the command's input files or lies inside an input folder (it would replace
    what the command reads: the model, the ground truth, a frame)."""
    target = out.resolve()
    for f in files:
        if target == Path(f).resolve():
            raise ValueError(f"--output: {out} is the input {f}; write the result elsewhere")
    for d in folders:
        root = Path(d).resolve()
        if target == root or root in target.parents:
            raise ValueError(f"--output: {out} lies inside {d}, which the command reads; write the result elsewhere")


def _content_key(model: Path, capture: Path) -> str:
    """What a resumed ``propose`` depends on: the model file's content (SHA-256) and every file of the capture
    folder (relative path, size, modification time)."""
    digest = hashlib.sha256()
    with open(model, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    for path in sorted(p for p in capture.rglob("*") if p.is_file()):
        stat = path.stat()
        digest.update(f"{path.relative_to(capture)}:{stat.st_size}:{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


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
    """Propose on ``frames`` (positions in ``capture``) into ``out`` (.npz), resumably: finished chunks wait in
    ``out.parts/`` until the whole file is written atomically, so an interrupted run loses nothing and never leaves
    a partial ``out``. Chunks resume only for the same ``model_id`` (what the results depend on: ``_content_key``
    in the CLI) and frames; others left there are removed. Its ``frames`` array holds each row's frame number
    (``Capture.frame_numbers``).
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    parts = out.with_name(out.name + ".parts")
    parts.mkdir(exist_ok=True)
    numbers = capture.frame_numbers
    job = hashlib.sha256(json.dumps({"model": model_id, "frames": [numbers[i] for i in frames]}).encode()
                         ).hexdigest()[:16]
    for stale in parts.iterdir():  # chunks of another job (other model, frames or capture files) never resume
        if not stale.name.startswith(job):
            stale.unlink()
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
    arrays["frames"] = np.asarray([numbers[i] for i in frames], dtype=np.int64)  # the files' frame numbers
    arrays["limbs"] = np.asarray(detector.limbs)
    _save_npz_atomic(out, arrays)
    shutil.rmtree(parts)
    return out


def _cmd_fit(args: argparse.Namespace) -> int:

    _check_output_file(args.output)
    _check_not_an_input(Path(args.output), folders=[args.capture])
    cap = _open_capture(args.capture)
    frames = parse_frames(args.frames, cap.frame_numbers)
    det = Detector.fit(cap, frames, DetectorConfig(seed=args.seed))
    det.save(args.output)
    print(f"wrote {args.output}: {det}")
    return 0


def _cmd_propose(args: argparse.Namespace) -> int:

    _check_output_file(args.output)
    _check_not_an_input(Path(args.output), files=[args.model], folders=[args.capture])
    det = Detector.load(args.model)
    cap = _open_capture(args.capture)
    _check_same_cameras(det, cap)
    frames = parse_frames(args.frames, cap.frame_numbers)
    model_id = _content_key(Path(args.model), Path(args.capture))
    try:
        out = propose_to_file(det, cap, frames, Path(args.output), model_id=model_id)
    except KeyboardInterrupt:
        parts = Path(args.output).with_name(Path(args.output).name + ".parts")
        kept = len(list(parts.glob("*.npz"))) * _CHUNK_FRAMES if parts.is_dir() else 0
        print(f"limbtorch propose: interrupted; {min(kept, len(frames))} of {len(frames)} frames kept in {parts}; "
              "rerun the same command to resume", file=sys.stderr)
        return 130
    print(f"wrote {out}: {len(frames)} frames x {len(det.limbs)} limbs x top-{det.config.top_k}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:

    det = Detector.load(args.model)
    cap = _open_capture(args.capture)
    _check_same_cameras(det, cap)
    _, scores = evaluate_capture(det, cap, parse_frames(args.frames, cap.frame_numbers))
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
