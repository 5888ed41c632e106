"""Silhouettes and visual hulls on the real captures in ../shared/data (skipped when the data is absent).

Utrecht: fit on background.avi, segment video.avi, carve at 2 cm, reproject; the reprojection matches each
view's silhouette (IoU, median over views and frames) for both calibrations, and for MOG2's silhouettes.
Middlebury dino: the README's silhouette recipe and the dense carving's bounding box against the tight box.
``examples/real_hulls.py`` does the same with pictures.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import cv2
import numpy as np
import pytest
import torch

from limbtorch.capture import Capture
from limbtorch.carving import visual_hull
from limbtorch.io import read_calibration
from limbtorch.io.calibration import read_middlebury_par
from limbtorch.silhouette import BackgroundModel, clean_masks
from limbtorch.viz import reproject_hull
from tests.conftest import data_path

# Silhouettes: shadows off the floor (MOG2's test), a low foreground prior against compression noise, opening
# against the one-pixel shift of camera 2 between the background and the video recording, small blobs removed.
_SHAPE = {"open_px": 3, "close_px": 3, "min_blob_px": 500}
_BOX = torch.tensor([[-1.5, -2.0, -2.2], [2.0, 1.5, 0.0]], dtype=torch.float64)  # floor z = 0, up is -z


def _iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a & b).flatten(2).sum(-1) / (a | b).flatten(2).sum(-1).clamp_min(1)  # (B, V)


def _mog2(background: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    subs = [cv2.createBackgroundSubtractorMOG2() for _ in range(background.shape[1])]
    for frame in background.permute(0, 1, 3, 4, 2).numpy():
        for sub, image in zip(subs, frame, strict=True):
            sub.apply(np.ascontiguousarray(image[..., ::-1]))
    labels = [[sub.apply(np.ascontiguousarray(image[..., ::-1]), learningRate=0) for sub, image in
               zip(subs, frame, strict=True)] for frame in frames.permute(0, 1, 3, 4, 2).numpy()]
    return torch.from_numpy(np.asarray(labels) == 255)  # 127 = shadow: background, as OpenCV means it


@pytest.mark.slow
def test_utrecht_hull_reprojects_onto_the_silhouettes() -> None:
    root = data_path("utrecht")
    cams = [root / f"cam{i}" for i in range(1, 5)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the videos differ in length by a frame
        cap = Capture.from_files(calibration=[c / "config.xml" for c in cams], videos=[c / "video.avi" for c in cams],
                                 backgrounds=[c / "background.avi" for c in cams], units="mm")
        background = cap.background(max_frames=20)
    alt = read_calibration([root / "alt_calibration" / f"cam{i}" / "config.xml" for i in range(1, 5)], units="mm",
                           image_size=cap.rig.sizes)
    idx = np.linspace(0, len(cap) - 1, 10).round().astype(int).tolist()  # 10 frames spread through the video
    frames = cap.frames(idx)
    model = BackgroundModel.fit(background)
    masks = {"ours": model.foreground(frames, prior_fg=0.01, shadow_tau=0.5, **_SHAPE),
             "mog2": clean_masks(_mog2(background, frames), **_SHAPE)}
    results = {}
    for cal, rig in (("config", cap.rig), ("alt_calibration", alt)):
        for name, m in masks.items():
            drawn = reproject_hull(visual_hull(m, rig, _BOX, 0.02), rig)
            results[cal, name] = float(_iou(drawn, m).median())
    print({f"{c}/{n}": round(v, 3) for (c, n), v in results.items()})
    # Measured (30 background frames, 11 frames): config 0.931, alt 0.927; MOG2 0.928 and 0.928.
    assert all(v >= 0.75 for v in results.values()), results


def _disk(r: int) -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(-r, r + 1), torch.arange(-r, r + 1), indexing="ij")
    return (yy.square() + xx.square() <= r * r).float()


def test_dino_hull_bounding_box() -> None:
    from kornia.morphology import dilation, erosion

    root = data_path("middlebury_dino")
    rig = read_middlebury_par(root / "dinoSR_par.txt")
    names = (root / "dinoSR_good_silhouette_images.txt").read_text().split()
    rig = rig.select([rig.names.index(n) for n in names])
    images = np.stack([cv2.imread(str(root / n)) for n in names])  # (V, H, W, 3)
    # The README's recipe: threshold at 0.19, dilate by 10 px, erode by 7 px (disks).
    thr = torch.from_numpy((images.astype(np.float32) / 255 > 0.19).any(-1)).float()[:, None]
    masks = erosion(dilation(thr, _disk(10)), _disk(7))[:, 0] > 0.5  # (V, H, W)
    tight = torch.tensor([[-0.061897, -0.018874, -0.057845], [0.010897, 0.068227, 0.015495]], dtype=torch.float64)
    hull = visual_hull(masks, rig, torch.stack([tight[0] - 0.03, tight[1] + 0.03]), 0.001)
    bounds, nonempty = hull.bounds()
    off_mm = ((bounds[0] - tight) * 1000).abs()  # (2, 3) min faces, max faces
    assert nonempty.all()
    # Measured: 0, 8, 1 mm on the min faces and 0.2, 0.1, 0.3 mm on the max faces. Every camera of the ring
    # looks down by 13-19 degrees (the sign of its optical axis's y), so the space under the dino's base stays
    # hidden behind it in every view: the hull extends ~8 mm below the base (about base half-width x tan 15 deg).
    elevation = torch.rad2deg(torch.asin(rig.R[:, 2, 1]))
    assert (elevation < -10).all()
    bottom = (0, 1)  # min y
    others = [(i, j) for i in range(2) for j in range(3) if (i, j) != bottom]
    assert all(float(off_mm[i, j]) <= 5.0 for i, j in others), off_mm
    assert float(off_mm[bottom]) <= 10.0 and math.isfinite(float(off_mm[bottom]))
    # No silhouette-based carving from these views can do better: cut the hull at the tight box's bottom, draw
    # the cut hull's silhouettes and carve them again; the hull grows the same slab back, since those voxels
    # project inside the cut hull's silhouette in every view.
    centres_y = hull.centres()[..., 1]
    cut = dataclasses.replace(hull, occupied=hull.occupied & (centres_y - 0.0005 >= tight[0, 1]))
    assert float(cut.bounds()[0][0, 0, 1]) >= float(tight[0, 1])
    again = visual_hull(reproject_hull(cut, rig)[0], rig, torch.stack([tight[0] - 0.03, tight[1] + 0.03]), 0.001)
    assert float((again.bounds()[0][0, 0, 1] - bounds[0, 0, 1]).abs()) <= 0.001 + 1e-9
