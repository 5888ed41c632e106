"""Pictures of G-subjects (the ``generalisation`` benchmark): detectors fitted on subjects 0, 1 and 2 of the built-in
capture (frames 0-499 each, pooled) proposing on subject 3, with crops of the image alone (the default) and with the
silhouette channel (``DetectorConfig(silhouette_channel=True)``).

For each chosen frame one PNG: the four views with every limb's best proposal, in the paper's Fig. 5 colours, the
image-only detector's above the silhouette channel's.

Run: ``python examples/g_subjects_pictures.py [--out DIR] [--frames 550] [--image-model F --channel-model F]`` (a
model not given is fitted: several minutes each).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

import limbtorch as lt
from limbtorch.viz import draw_proposals, mosaic, write_png


def _detector(path: str | None, subjects: list[lt.Capture], channel: bool) -> lt.Detector:
    if path is not None:
        det = lt.Detector.load(path)
        if det.config.silhouette_channel != channel:
            raise ValueError(f"{path}: expected a model with silhouette_channel={channel}")
        return det
    return lt.Detector.fit(subjects, [range(500)] * 3, lt.DetectorConfig(silhouette_channel=channel))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="out/g_subjects", help="folder for the PNGs")
    parser.add_argument("--frames", type=int, nargs="+", default=[550], help="subject 3's frames (the test: 500-599)")
    parser.add_argument("--image-model", help="the image-only detector fitted on subjects 0-2")
    parser.add_argument("--channel-model", help="the silhouette-channel detector fitted on subjects 0-2")
    args = parser.parse_args()
    subjects = [lt.synthetic.make_capture(frames=600, views=4, size=(480, 640), seed=s) for s in (0, 1, 2)]
    test = lt.synthetic.make_capture(frames=600, views=4, size=(480, 640), seed=3)
    detectors = {name: lt.runner.detector_for(_detector(path, subjects, channel), test)
                 for name, path, channel in (("image only", args.image_model, False),
                                             ("silhouette channel", args.channel_model, True))}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for frame in args.frames:
        frames = test.frames([frame])
        rows = []
        for name, det in detectors.items():
            views = draw_proposals(frames, det.rig, det.propose(frames), top=1, thickness=2)
            for img in views:
                cv2.putText(img, name, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
            rows.append(mosaic(views))
        path = out / f"g_subjects_frame{frame:04d}.png"
        write_png(path, np.concatenate(rows, 0))
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
