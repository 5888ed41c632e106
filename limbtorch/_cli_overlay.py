"""``limbtorch overlay``: a video of a capture with the detector's proposals drawn on every view (Fig. 5)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from limbtorch._cli_detect import check_not_an_input, check_output_file
from limbtorch.capture import Capture
from limbtorch.detector import Detector
from limbtorch.runner import CHUNK_FRAMES, detector_for, parse_frames
from limbtorch.viz import draw_overlay, proposals_panel, write_video

__all__ = ["overlay_images", "register"]


def register(subparsers: Any) -> None:
    """Add the ``overlay`` sub-command."""
    p = subparsers.add_parser(
        "overlay", help="a video of a capture with the proposals drawn on every view",
        description="Propose on the capture's frames and write a video: every view in a mosaic, each limb's best "
                    "proposal drawn as a projected limb in the paper's colours (Fig. 5), the next top-K as faint "
                    "dots, the frame number and each limb's best log ratio below; --panel adds a 3D view "
                    "(matplotlib). Written atomically (a temporary file renamed at the end).",
        epilog="example:\n  limbtorch overlay model.safetensors capture -o overlay.mp4 --frames 0:100 --panel",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="model file")
    p.add_argument("capture", help="capture folder")
    p.add_argument("--output", "-o", required=True, help="video file (.mp4, OpenCV's mp4v)")
    p.add_argument("--frames", help="frames, 'a:b' or 'a:b:s' (default all)")
    p.add_argument("--top", type=int, default=5, help="proposals shown per limb (the best drawn; default 5)")
    p.add_argument("--panel", action="store_true", help="add a 3D side panel of the proposals (needs matplotlib)")
    p.add_argument("--fps", type=float, default=None, help="video frame rate (default the capture's, else 25)")
    p.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Check the arguments, then propose and draw chunk by chunk into the video; returns the exit status."""
    out = check_output_file(args.output)
    if out.suffix.lower() != ".mp4":
        raise ValueError(f"--output: expected a .mp4 file name, got {out}")
    check_not_an_input(out, files=[args.model], folders=[args.capture])
    if args.top < 1:
        raise ValueError(f"--top: expected a positive count, got {args.top}")
    if args.fps is not None and not args.fps > 0:
        raise ValueError(f"--fps: expected a positive frame rate, got {args.fps}")
    if args.panel:
        _check_matplotlib()
    det = Detector.load(args.model)
    cap = Capture.open(args.capture)
    det = detector_for(det, cap)
    frames = parse_frames(args.frames, cap.frame_numbers)
    fps = args.fps or cap.fps or 25.0
    images = overlay_images(det, cap, frames, top=args.top, panel=args.panel)
    bar = tqdm(images, total=len(frames), desc="overlay", unit="frame")
    try:
        path, count = write_video(out, bar, fps)
    except KeyboardInterrupt:
        print(f"limbtorch overlay: interrupted; nothing written to {out}", file=sys.stderr)
        return 130
    finally:
        bar.close()
    print(f"wrote {path}: {count} frames at {fps:g} fps")
    return 0


def _check_matplotlib() -> None:
    try:
        import matplotlib  # noqa: F401
    except ImportError as err:
        raise ValueError("--panel: the 3D panel needs matplotlib; pip install matplotlib") from err


def overlay_images(det: Detector, cap: Capture, frames: list[int], *, top: int = 5,
                   panel: bool = False) -> Iterator[np.ndarray]:
    """One overlay image (``viz.draw_overlay``, plus ``viz.proposals_panel`` on the right with ``panel``) per frame
    position in ``frames``, proposed ``CHUNK_FRAMES`` at a time."""
    numbers = cap.frame_numbers
    for start in range(0, len(frames), CHUNK_FRAMES):
        chunk = frames[start : start + CHUNK_FRAMES]
        batch = cap.frames(chunk)
        props = det.propose(batch)
        for b, position in enumerate(chunk):
            image = draw_overlay(batch, cap.rig, props, b, top=top, number=numbers[position])
            if panel:
                side = proposals_panel(props, b, size_px=(image.shape[0], image.shape[0]), top=top)
                image = np.concatenate([image, side], axis=1)
            yield image
