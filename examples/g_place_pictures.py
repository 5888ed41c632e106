"""Pictures of the G-place split (the ``generalisation`` benchmark): fit on half a lap of the built-in circle walk
(frames 0-99), propose on the other half, where the person stands elsewhere and is seen from other sides.

For each chosen test frame one PNG: the four views with every limb's best proposal (thick) and the next four
(thin), in the paper's Fig. 5 colours, and the search boxes of the person-relative search drawn as white
rectangles around the projected box corners (the default), beside the same frame with the paper's world-fixed
boxes (``search="world"``, a detector fitted that way).

Run: ``python examples/g_place_pictures.py [--out DIR] [--frames 120 160 200] [--model-person F --model-world F]``
(without model files both detectors are fitted, about a minute each).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

import limbtorch as lt
from limbtorch.viz import draw_proposals, mosaic, write_png


def _detector(cap: lt.Capture, search: str, path: str | None) -> lt.Detector:
    if path is not None:
        return lt.Detector.load(path)
    return lt.Detector.fit(cap, range(100), lt.DetectorConfig(search=search), progress=True)


def _draw_boxes(views: list[np.ndarray], rig: lt.CameraRig, boxes: torch.Tensor) -> None:
    """Each (2, 3) box of ``boxes`` (L, 2, 3) as the rectangle around its projected corners, in every view."""
    corner = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])  # (8, 3) min/max picks
    for box in boxes.to(rig.dtype):
        points = torch.where(corner.bool(), box[1], box[0])  # (8, 3)
        pixels, _, valid = rig.project(points[None])  # (1, V, 8, 2), (1, V, 8)
        for v, img in enumerate(views):
            if bool(valid[0, v].all()):
                lo, hi = pixels[0, v].amin(0).round().int().tolist(), pixels[0, v].amax(0).round().int().tolist()
                cv2.rectangle(img, tuple(lo), tuple(hi), (255, 255, 255), 1, cv2.LINE_AA)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="out/g_place", help="folder for the PNGs")
    parser.add_argument("--frames", type=int, nargs="+", default=[120, 160, 200], help="test frames (110-210)")
    parser.add_argument("--model-person", help="a detector fitted on frames 0-99 with search='person'")
    parser.add_argument("--model-world", help="a detector fitted on frames 0-99 with search='world'")
    args = parser.parse_args()
    cap = lt.synthetic.make_capture(frames=211, views=4, seed=0)
    detectors = {"person": _detector(cap, "person", args.model_person),
                 "world": _detector(cap, "world", args.model_world)}
    for index in args.frames:
        frames = cap.frames([index])
        panels = []
        for name, det in detectors.items():
            props = det.propose(frames)
            boxes, _ = det.search_boxes(frames)
            views = draw_proposals(frames, det.rig, props, top=5)
            _draw_boxes(views, det.rig, boxes[0])
            for img in views:
                cv2.putText(img, f"search={name}  frame {index}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                            (255, 255, 255), 1, cv2.LINE_AA)
            panels.append(mosaic(views, columns=2))
        path = write_png(Path(args.out) / f"g_place_{index:03d}.png", mosaic(panels, columns=2))
        print(path)


if __name__ == "__main__":
    main()
