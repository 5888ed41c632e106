"""``limbtorch export``: a proposals file's best proposals as joints for other tools (TRC, JSON, C3D)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from limbtorch.io.export import EXPORT_FORMATS, export_proposals

__all__ = ["register"]


def register(subparsers: Any) -> None:
    """Add the ``export`` sub-command."""
    p = subparsers.add_parser(
        "export", help="write proposals' best limb end points as TRC (OpenSim), JSON (EasyMocap) or C3D",
        description="Write the best proposal's limb end points (joints) of every frame: TRC for OpenSim, per-frame "
                    "JSON in EasyMocap's keypoints3d form (a folder), or C3D (pip install 'limbtorch[export]'). "
                    "Frames and joints without a valid proposal are written as missing.",
        epilog="examples:\n  limbtorch export walk.npz -o walk.trc\n  limbtorch export walk.npz -o keypoints3d "
               "--format json\n  limbtorch export walk.npz -o walk.c3d --fps 50",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("proposals", help="a proposals file written by limbtorch propose (.npz)")
    p.add_argument("-o", "--output", required=True, help="file (.trc, .c3d) or new folder (json) to write")
    p.add_argument("--format", choices=EXPORT_FORMATS, default=None,
                   help="default: from the output's suffix (.trc, .c3d; anything else: json)")
    p.add_argument("--fps", type=float, default=None, help="frame rate (default: the one the proposals recorded)")
    p.add_argument("--up", choices=("y", "z"), default=None,
                   help="up axis of the output (TRC default y, OpenSim's: world x, y, z written as z, x, y; C3D "
                        "default z: the world axes)")
    p.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    """Export; returns the exit status."""
    out = Path(args.output)
    if out.resolve() == Path(args.proposals).resolve():
        raise ValueError(f"-o: {out} is the proposals file itself")
    written = export_proposals(args.proposals, out, format=args.format, fps=args.fps, up=args.up)
    print(f"wrote {written}")
    return 0
