"""Sub-commands of the detector: ``demo``, ``fit``, ``propose``, ``evaluate``."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from limbtorch import synthetic
from limbtorch.capture import Capture
from limbtorch.detector import Detector
from limbtorch.metrics import evaluate_capture, format_table
from limbtorch.models import DetectorConfig
from limbtorch.runner import (
    CHUNK_FRAMES,
    content_key,
    detector_for,
    output_paths,
    parse_frames,
    propose_captures,
    propose_to_file,
)
from limbtorch.viz import draw_proposals, eigen_figure, mosaic, write_png

__all__ = ["check_not_an_input", "check_output_file", "parse_frames", "propose_to_file", "register"]


def check_output_file(path: str) -> Path:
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


def check_not_an_input(out: Path, *, files: Sequence[str] = (), folders: Sequence[str] = ()) -> None:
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


def _open_capture(path: str) -> Capture:

    return Capture.open(path)


def _cmd_fit(args: argparse.Namespace) -> int:

    check_output_file(args.output)
    check_not_an_input(Path(args.output), folders=args.captures)
    caps = [_open_capture(c) for c in args.captures]
    frames = [parse_frames(args.frames, cap.frame_numbers) for cap in caps]
    if len(caps) == 1:
        det = Detector.fit(caps[0], frames[0], DetectorConfig(seed=args.seed))
    else:  # several subjects or sessions pooled; the model runs on the first capture's cameras
        det = Detector.fit(caps, frames, DetectorConfig(seed=args.seed))
    det.save(args.output)
    print(f"wrote {args.output}: {det}")
    return 0


def _cmd_propose(args: argparse.Namespace) -> int:
    if len(args.captures) > 1 or args.ray is not None:
        return _propose_batch(args)
    capture = args.captures[0]
    check_output_file(args.output)
    check_not_an_input(Path(args.output), files=[args.model], folders=[capture])
    det = Detector.load(args.model)
    cap = _open_capture(capture)
    det = detector_for(det, cap)
    frames = parse_frames(args.frames, cap.frame_numbers)
    model_id = content_key(Path(args.model), Path(capture))
    try:
        out = propose_to_file(det, cap, frames, Path(args.output), model_id=model_id)
    except KeyboardInterrupt:
        parts = Path(args.output).with_name(Path(args.output).name + ".parts")
        kept = len(list(parts.glob("*.npz"))) * CHUNK_FRAMES if parts.is_dir() else 0
        print(f"limbtorch propose: interrupted; {min(kept, len(frames))} of {len(frames)} frames kept in {parts}; "
              "rerun the same command to resume", file=sys.stderr)
        return 130
    print(f"wrote {out}: {len(frames)} frames x {len(det.limbs)} limbs x top-{det.config.top_k}")
    return 0


def _propose_batch(args: argparse.Namespace) -> int:
    """Several captures (``-o`` a folder, one ``<capture folder name>.npz`` each), or any number on Ray."""
    if len(args.captures) == 1:
        outs = [Path(args.output)]
    else:
        folder = Path(args.output)
        if (folder.suffix == ".npz" or folder.exists()) and not folder.is_dir():
            raise ValueError(f"--output: with {len(args.captures)} captures -o is a folder for one "
                             f"<capture folder name>.npz each, got the file {folder}")
        outs = output_paths(args.captures, folder)
    for out in outs:
        check_output_file(str(out))
        check_not_an_input(out, files=[args.model], folders=args.captures)
    ray = True if args.ray == "" else args.ray if args.ray is not None else False
    try:
        summary = propose_captures(args.model, args.captures, outs, frames=args.frames, ray=ray, workers=args.workers)
    except ImportError as err:  # --ray without Ray installed
        print(f"limbtorch propose: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("limbtorch propose: interrupted; the captures reported ok are written, the others' finished chunks "
              "are kept in <output>.parts/; rerun the same command to resume", file=sys.stderr)
        return 130
    return 1 if summary.failures else 0


def _cmd_evaluate(args: argparse.Namespace) -> int:

    det = Detector.load(args.model)
    cap = _open_capture(args.capture)
    det = detector_for(det, cap)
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
    fig = eigen_figure(dict(zip(det.limbs, det.models.appearance, strict=True)), cap.rig.num_views,
                       det.config.image_channels, size, silhouette=det.config.silhouette_channel)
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

    p = subparsers.add_parser("fit", help="fit a detector on capture folders with joints (several are pooled)")
    p.add_argument("captures", nargs="+", metavar="CAPTURE",
                   help="capture folder(s): several pool their subjects and sessions (the same camera count)")
    p.add_argument("--output", "-o", required=True, help="model file (.safetensors)")
    p.add_argument("--frames", help="training frames of each capture, 'a:b' (default all)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_fit)

    p = subparsers.add_parser(
        "propose", help="write proposals for one or many captures (resumable; optionally on Ray)",
        description="One capture: -o is the proposals file. Several: -o is a folder, each capture writes "
                    "<capture folder name>.npz there; a capture that fails is reported and skipped, the exit status "
                    "is 1 when any failed.",
        epilog="examples:\n  limbtorch propose model.safetensors trial01 -o trial01.npz\n"
               "  limbtorch propose model.safetensors trials/* -o proposals/\n"
               "  limbtorch propose model.safetensors trials/* -o proposals/ --ray            (a local Ray cluster)\n"
               "  limbtorch propose model.safetensors trials/* -o proposals/ --ray=head:6379  (an existing one)",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="model file")
    p.add_argument("captures", nargs="+", metavar="CAPTURE", help="capture folder(s)")
    p.add_argument("--output", "-o", required=True, help="proposals file (.npz); a folder for several captures")
    p.add_argument("--frames", help="frames, 'a:b' (default all), the same in every capture")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run on Ray (pip install 'limbtorch[ray]'): a new local cluster, or the cluster at ADDRESS "
                        "(e.g. auto, head:6379, ray://head:10001); give it after the captures or as --ray=ADDRESS")
    p.add_argument("--workers", type=int, default=None, help="Ray workers, one CPU each (default: every CPU)")
    p.set_defaults(func=_cmd_propose)

    p = subparsers.add_parser("evaluate", help="per-limb accuracy table on a capture with joints")
    p.add_argument("model", help="model file")
    p.add_argument("capture", help="capture folder")
    p.add_argument("--frames", help="frames, 'a:b' (default all)")
    p.set_defaults(func=_cmd_evaluate)
