"""``limbtorch info``: what a capture holds (cameras, frames, background, joints)."""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from limbtorch._cli_detect import check_not_an_input, check_output_file
from limbtorch.capture import Capture
from limbtorch.models import DetectorConfig
from limbtorch.silhouette import BackgroundModel
from limbtorch.viz import draw_joints, draw_masks, mosaic, write_png

__all__ = ["describe", "preview_image", "register"]


def register(subparsers: Any) -> None:
    """Add the ``info`` sub-command."""
    p = subparsers.add_parser(
        "info", help="describe a capture: cameras, frames, background, joints",
        description="Describe a capture folder (calibration.json + video/ or frames/, or one folder per camera "
                    "with config.xml + video.avi as ../shared/data/utrecht), or a capture given file by file.",
        epilog="examples:\n  limbtorch info ../shared/data/utrecht\n"
               "  limbtorch info --calibration cam1.xml cam2.xml --videos cam1.avi cam2.avi --units mm\n"
               "  limbtorch info capture --preview preview.png --preview-frame 100",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("capture", nargs="?", help="capture folder")
    p.add_argument("--calibration", nargs="+", metavar="FILE",
                   help="calibration: one file for all cameras, or one per camera in camera order")
    p.add_argument("--videos", nargs="+", metavar="FILE", help="one video (or image folder) per camera")
    p.add_argument("--backgrounds", nargs="+", metavar="FILE", help="one background video per camera")
    p.add_argument("--joints", metavar="NPZ", help="joints.npz")
    p.add_argument("--units", choices=("m", "cm", "mm"), default=None,
                   help="translation units of OpenCV calibration files (default: m; mm for camN/config.xml folders)")
    p.add_argument("--preview", metavar="PNG",
                   help="draw every view of one frame: the silhouettes (from a background model fitted on the "
                        "background frames) and the joints projected; the check for a wrong calibration or unit")
    p.add_argument("--preview-frame", type=int, default=None, metavar="N",
                   help="frame number drawn by --preview (default the first)")
    p.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Open the capture and print its description; returns the exit status."""
    if (args.capture is None) == (args.calibration is None):
        raise ValueError("give a capture folder, or --calibration with --videos (not both)")
    if args.preview is not None:
        if Path(args.preview).suffix.lower() != ".png":
            raise ValueError(f"--preview: expected a .png file name, got {args.preview}")
        check_output_file(args.preview)
        check_not_an_input(Path(args.preview), files=[*(args.calibration or ()), *(args.videos or ())],
                           folders=[args.capture] if args.capture else [])
    elif args.preview_frame is not None:
        raise ValueError("--preview-frame: goes with --preview PNG")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if args.capture is not None:
            cap = Capture.open(args.capture, units=args.units)
        else:
            if not args.videos:
                raise ValueError("--calibration needs --videos (one per camera)")
            calib = args.calibration[0] if len(args.calibration) == 1 else args.calibration
            cap = Capture.from_files(calibration=calib, videos=args.videos, backgrounds=args.backgrounds,
                                     joints=args.joints, units=args.units)
    for w in caught:
        print(f"limbtorch info: warning: {w.message}", file=sys.stderr)
    print(describe(cap, title=args.capture or ", ".join(args.calibration)))
    if args.preview is not None:
        image, notes = preview_image(cap, args.preview_frame)
        write_png(args.preview, image)
        print(f"preview: wrote {args.preview}; " + "; ".join(notes))
    return 0


def preview_image(cap: Capture, number: int | None = None) -> tuple[np.ndarray, list[str]]:
    """Every view of frame ``number`` (a ``Capture.frame_numbers`` entry; default the first) in a mosaic: the
    silhouettes as the detector would see them (a background model fitted as ``Detector.fit`` fits it, on the
    background frames; none without them) and the joints projected when the capture has joints.

    Returns:
        (H', W', 3) uint8 RGB, and lines saying what was drawn.
    """
    numbers = cap.frame_numbers
    if number is not None and number not in numbers:
        raise ValueError(f"--preview-frame: the capture has no frame {number} (numbered {numbers[0]}-{numbers[-1]})")
    position = 0 if number is None else numbers.index(number)
    frame = cap.frames([position])  # (1, V, 3, H, W)
    notes = []
    if cap.has_background:
        config = DetectorConfig()
        background = cap.background(max_frames=config.background_fit_frames)
        model = BackgroundModel.fit(background, components=min(config.background_components, len(background)),
                                    dtype=torch.float32)
        masks = model.foreground(frame, prior_fg=config.fg_prior)  # (1, V, H, W)
        views = draw_masks(frame, masks, cap.rig, color=(0, 160, 255))
        share = ", ".join(f"{n} {100 * float(m.float().mean()):.1f}%" for n, m in zip(cap.rig.names, masks[0],
                                                                                         strict=True))
        notes.append(f"silhouettes (blue) from {len(background)} background frames, foreground share {share}")
    else:
        views = [np.ascontiguousarray(frame[0, v, :, :h, :w].permute(1, 2, 0).numpy())
                 for v, (h, w) in enumerate(cap.rig.sizes)]
        notes.append("no background frames: drawn without silhouettes")
    if cap.joints is not None:
        joints = cap.joints[position]  # (J, 3)
        views = draw_joints(views, cap.rig, joints, cap.joint_names or ())
        _, _, inside = cap.rig.project(joints.to(cap.rig.dtype).nan_to_num(nan=float("inf")))  # (V, J)
        seen = ", ".join(f"{n} {int(k)}/{joints.shape[0]}" for n, k in zip(cap.rig.names, inside.sum(-1).tolist(),
                                                                            strict=True))
        notes.append(f"joints projected (white bones, red joints), inside each image: {seen}")
    else:
        notes.append("no joints")
    for name, img in zip(cap.rig.names, views, strict=True):
        scale = min(0.6, max(0.3, img.shape[1] / 700))  # 0.45 at 320 px wide
        cv2.putText(img, f"{name}  frame {numbers[position]}", (4, round(34 * scale)), cv2.FONT_HERSHEY_SIMPLEX,
                    scale, (255, 255, 0), 1, cv2.LINE_AA)
    return mosaic(views), notes


def describe(cap: Capture, title: str = "capture") -> str:
    """A human-readable summary of a capture (one line per camera)."""
    rig = cap.rig.to("cpu")
    lines = [f"capture: {title}", f"cameras: {rig.num_views}"]
    width = max(4, *(len(n) for n in rig.names))
    lines.append(f"  {'name':<{width}}  {'H x W':>9}  {'fx':>8}  {'fy':>8}  {'cx':>7}  {'cy':>7}  "
                 f"{'centre x, y, z (m)':>24}  {'k1':>8}")
    centres = rig.centers
    for v, name in enumerate(rig.names):
        h, w = rig.sizes[v]
        K, c = rig.K[v], centres[v].tolist()
        lines.append(f"  {name:<{width}}  {f'{h} x {w}':>9}  {K[0, 0]:8.2f}  {K[1, 1]:8.2f}  {K[0, 2]:7.2f}  "
                     f"{K[1, 2]:7.2f}  {c[0]:7.3f}, {c[1]:7.3f}, {c[2]:7.3f}  {float(rig.dist[v, 0]):8.4f}")
    fps = f"{cap.fps:g} fps" if cap.fps else "fps unknown"
    seconds = f", {len(cap) / cap.fps:.2f} s" if cap.fps else ""
    lines.append(f"frames: {len(cap)} ({fps}{seconds})")
    bg = cap.num_background_frames
    lines.append(f"background frames: {bg}" if bg else "background frames: none")
    if cap.joints is None:
        lines.append("joints: none")
    else:
        missing = cap.joints.isnan().any(-1).float().mean().item()
        names = ", ".join(cap.joint_names or ())
        lines.append(f"joints: {cap.joints.shape[1]} over {cap.joints.shape[0]} frames, "
                     f"{100 * missing:.1f}% missing: {names}")
    return "\n".join(lines)
