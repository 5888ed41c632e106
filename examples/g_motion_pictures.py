"""Pictures of G-motion (the ``generalisation`` benchmark): the default detector, fitted on the built-in circle walk
(subject 0, frames 0-499), proposing on the same subject and cameras driven by real motion capture
(``../shared/data/mocap/walk_figure8.bvh``, a figure-eight walk).

For each chosen frame one PNG: the four views with every limb's best proposal (thick) and the next four (thin), in
the paper's Fig. 5 colours, beside the same views with the true skeleton (white bones, red joints).

Run: ``python examples/g_motion_pictures.py [--out DIR] [--frames 40 70 160 190] [--model F]`` (without a model
file the detector is fitted, a few minutes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2

import limbtorch as lt
from limbtorch.body import JOINT_NAMES
from limbtorch.viz import draw_joints, draw_proposals, mosaic, write_png

_FIGURE8 = Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap" / "walk_figure8.bvh"


def _label(views: list, text: str) -> None:
    for img in views:
        cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="out/g_motion", help="folder for the PNGs")
    parser.add_argument("--frames", type=int, nargs="+", default=[40, 70, 160, 190],
                        help="figure-eight frames (the benchmark's: 29-90 and 151-199)")
    parser.add_argument("--model", help="a detector fitted on the circle walk's frames 0-499 (default config)")
    parser.add_argument("--bvh", default=str(_FIGURE8), help="the figure-eight motion capture")
    args = parser.parse_args()
    if args.model is not None:
        det = lt.Detector.load(args.model)
    else:
        det = lt.Detector.fit(lt.synthetic.make_capture(frames=600, views=4, seed=0), range(500), progress=True)
    walk = lt.synthetic.make_capture(frames=220, seed=0, motion=args.bvh, rig=det.rig)
    det = lt.runner.detector_for(det, walk)
    for index in args.frames:
        frames = walk.frames([index])
        views = draw_proposals(frames, det.rig, det.propose(frames), top=5)
        _label(views, f"limbtorch  frame {index}")
        truth = draw_joints([f.permute(1, 2, 0).numpy() for f in frames[0]], det.rig, walk.joints[index].double(),
                            JOINT_NAMES)
        _label(truth, f"truth  frame {index}")
        path = write_png(Path(args.out) / f"g_motion_{index:03d}.png",
                         mosaic([mosaic(views, columns=2), mosaic(truth, columns=2)], columns=2))
        print(path)


if __name__ == "__main__":
    main()
