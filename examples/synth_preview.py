"""Render a few frames of the built-in synthetic capture and write a preview mosaic with the skeleton drawn.

    python examples/synth_preview.py --out out/synth_preview.png            # procedural circle walk
    python examples/synth_preview.py --bvh ../shared/data/mocap/walk_figure8.bvh --out out/bvh_preview.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2

from limbtorch.synthetic import make_capture
from limbtorch.synthetic.cli import preview_mosaic


def main() -> None:
    """Parse the flags, render, write the PNG."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/synth_preview.png"))
    parser.add_argument("--frames", type=int, default=40, help="frames in the capture (the preview shows the middle)")
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bvh", type=Path, default=None)
    args = parser.parse_args()
    cap = make_capture(frames=args.frames, views=args.views, size=tuple(args.size), seed=args.seed,
                       motion="circle" if args.bvh is None else args.bvh, background_frames=0)
    mosaic = preview_mosaic(cap, len(cap) // 2)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), cv2.cvtColor(mosaic, cv2.COLOR_RGB2BGR))
    masks = cap.true_masks(len(cap) // 2)
    print(f"{args.out}: {cap}; person covers {masks.float().mean().item():.1%} of the pixels")


if __name__ == "__main__":
    main()
