"""``limbtorch info``: what a capture holds (cameras, frames, background, joints)."""

from __future__ import annotations

import argparse
import sys
import warnings
from typing import Any

from limbtorch.capture import Capture

__all__ = ["register", "describe"]


def register(subparsers: Any) -> None:
    """Add the ``info`` sub-command."""
    p = subparsers.add_parser(
        "info", help="describe a capture: cameras, frames, background, joints",
        description="Describe a capture folder (calibration.json + video/ or frames/, or one folder per camera "
                    "with config.xml + video.avi as ../shared/data/utrecht), or a capture given file by file.",
        epilog="examples:\n  limbtorch info ../shared/data/utrecht\n"
               "  limbtorch info --calibration cam1.xml cam2.xml --videos cam1.avi cam2.avi --units mm",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("capture", nargs="?", help="capture folder")
    p.add_argument("--calibration", nargs="+", metavar="FILE",
                   help="calibration: one file for all cameras, or one per camera in camera order")
    p.add_argument("--videos", nargs="+", metavar="FILE", help="one video (or image folder) per camera")
    p.add_argument("--backgrounds", nargs="+", metavar="FILE", help="one background video per camera")
    p.add_argument("--joints", metavar="NPZ", help="joints.npz")
    p.add_argument("--units", choices=("m", "cm", "mm"), default=None,
                   help="translation units of OpenCV calibration files (default: m; mm for camN/config.xml folders)")
    p.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Open the capture and print its description; returns the exit status."""
    if (args.capture is None) == (args.calibration is None):
        raise ValueError("give a capture folder, or --calibration with --videos (not both)")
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
    return 0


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
