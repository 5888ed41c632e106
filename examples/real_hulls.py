"""Silhouettes and visual hulls of the real captures in ../shared/data, with pictures.

Utrecht (4 cameras): a background mixture fitted on ``background.avi``, silhouettes of frames spread through
``video.avi``, the visual hull at 2 cm, and its reprojection into every view, for both calibrations and with
OpenCV MOG2 silhouettes alongside; the IoU of reprojection and silhouette per view and frame. Middlebury dino:
the README's silhouette recipe, the dense carving and its bounding box against the README's tight box, and the
same hull cut at the tight box's bottom and carved again from its own silhouettes (what the views cannot see).

Pictures (``--out``, default ``out/real_hulls``): ``utrecht_<calibration>_<masks>.png`` (per view: the frame,
silhouette only in red, hull reprojection only in blue, both in green) and ``dino_hull.png``.

Run: ``python examples/real_hulls.py [--out DIR] [--background-frames 30] [--frames 11] [--voxel-m 0.02]``
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

from limbtorch.capture import Capture
from limbtorch.carving import visual_hull
from limbtorch.io import read_calibration
from limbtorch.io.calibration import read_middlebury_par
from limbtorch.silhouette import BackgroundModel, clean_masks
from limbtorch.viz import reproject_hull

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
UTRECHT_BOX = ((-1.5, -2.0, -2.2), (2.0, 1.5, 0.0))  # metres: the studio floor (z = 0, up is -z) around the chair
# shadows on the floor, compression noise, a camera that moved by a pixel between the two recordings
CLEANUP = {"prior_fg": 0.01, "shadow_tau": 0.5, "open_px": 3, "close_px": 3, "min_blob_px": 500}
DINO_TIGHT = ((-0.061897, -0.018874, -0.057845), (0.010897, 0.068227, 0.015495))  # README.txt


def overlay(frames: torch.Tensor, masks: torch.Tensor, drawn: torch.Tensor) -> np.ndarray:
    """(V, 3, H, W) uint8 frame, silhouettes and reprojections (V, H, W) -> one BGR row of the V views."""
    tiles = []
    for image, m, d in zip(frames.permute(0, 2, 3, 1).numpy(), masks.numpy(), drawn.numpy(), strict=True):
        colour = np.zeros_like(image)
        colour[m & ~d] = (255, 0, 0)
        colour[~m & d] = (0, 0, 255)
        colour[m & d] = (0, 255, 0)
        shown = np.where((m | d)[..., None], (0.45 * image + 0.55 * colour), image).astype(np.uint8)
        tiles.append(cv2.cvtColor(shown, cv2.COLOR_RGB2BGR))
    return np.concatenate(tiles, 1)


def iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, V) IoU of (B, V, H, W) masks."""
    return (a & b).flatten(2).sum(-1) / (a | b).flatten(2).sum(-1).clamp_min(1)


def mog2_masks(background: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """OpenCV MOG2 per view, trained on the background frames; foreground = label 255 (shadows: background)."""
    def bgr(x: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(x.permute(0, 1, 3, 4, 2).numpy()[..., ::-1])

    subs = [cv2.createBackgroundSubtractorMOG2() for _ in range(background.shape[1])]
    for frame in bgr(background):
        for sub, image in zip(subs, frame, strict=True):
            sub.apply(image)
    labels = [[sub.apply(image, learningRate=0) for sub, image in zip(subs, frame, strict=True)]
              for frame in bgr(frames)]
    return torch.from_numpy(np.asarray(labels) == 255)


def utrecht(out: Path, n_background: int, n_frames: int, voxel_m: float) -> dict:
    root = DATA / "utrecht"
    cams = [root / f"cam{i}" for i in range(1, 5)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the videos differ in length by a frame
        cap = Capture.from_files(calibration=[c / "config.xml" for c in cams], videos=[c / "video.avi" for c in cams],
                                 backgrounds=[c / "background.avi" for c in cams], units="mm")
        background = cap.background(max_frames=n_background)
    rigs = {"config": cap.rig,
            "alt_calibration": read_calibration([root / "alt_calibration" / f"cam{i}" / "config.xml"
                                                 for i in range(1, 5)], units="mm", image_size=cap.rig.sizes)}
    idx = np.linspace(0, len(cap) - 1, n_frames).round().astype(int).tolist()
    frames = cap.frames(idx)
    model = BackgroundModel.fit(background)
    shapes = {k: v for k, v in CLEANUP.items() if k not in ("prior_fg", "shadow_tau")}
    masks = {"ours": model.foreground(frames, **CLEANUP), "mog2": clean_masks(mog2_masks(background, frames), **shapes)}
    box = torch.tensor(UTRECHT_BOX, dtype=torch.float64)
    report: dict = {"frames": idx, "background_frames": int(background.shape[0]), "voxel_m": voxel_m}
    for cal, rig in rigs.items():
        for name, m in masks.items():
            hull = visual_hull(m, rig, box, voxel_m)
            drawn = reproject_hull(hull, rig)
            scores = iou(drawn, m)  # (B, V)
            key = f"{cal}_{name}"
            report[key] = {"median_iou": float(scores.median()),
                           "median_iou_per_view": scores.median(0).values.tolist(),
                           "iou": scores.tolist()}
            print(f"utrecht {key}: median IoU {float(scores.median()):.3f}, per view "
                  f"{[round(x, 3) for x in scores.median(0).values.tolist()]}")
            middle = len(idx) // 2
            cv2.imwrite(str(out / f"utrecht_{key}.png"), overlay(frames[middle], m[middle], drawn[middle])[::2, ::2])
    return report


def dino_masks(root: Path) -> tuple[list[str], torch.Tensor, torch.Tensor]:
    """The README's recipe on its good images: threshold 0.19, dilate 10 px, erode 7 px (disks)."""
    from kornia.morphology import dilation, erosion

    names = [n.strip() for n in (root / "dinoSR_good_silhouette_images.txt").read_text().split() if n.strip()]
    images = torch.from_numpy(np.stack([cv2.imread(str(root / n))[..., ::-1].copy() for n in names]))
    images = images.permute(0, 3, 1, 2)  # (V, 3, H, W) uint8 RGB
    thr = (images.float() / 255 > 0.19).any(1, keepdim=True).float()  # (V, 1, H, W)

    def disk(r: int) -> torch.Tensor:
        yy, xx = torch.meshgrid(torch.arange(-r, r + 1), torch.arange(-r, r + 1), indexing="ij")
        return (yy.square() + xx.square() <= r * r).float()

    return names, images, erosion(dilation(thr, disk(10)), disk(7))[:, 0] > 0.5


def dino(out: Path) -> dict:
    root = DATA / "middlebury_dino"
    rig = read_middlebury_par(root / "dinoSR_par.txt")
    names, images, masks = dino_masks(root)
    rig = rig.select([rig.names.index(n) for n in names])
    tight = torch.tensor(DINO_TIGHT, dtype=torch.float64)
    box = torch.stack([tight[0] - 0.03, tight[1] + 0.03])
    hull = visual_hull(masks, rig, box, 0.001)
    bounds, _ = hull.bounds()
    diff = (bounds[0] - tight) * 1000  # (2, 3) mm, min face then max face
    print(f"dino: hull box {bounds[0].tolist()}\n  min faces off by {diff[0].tolist()} mm\n  max faces off by "
          f"{diff[1].tolist()} mm")
    drawn = reproject_hull(hull, rig)
    # The ring looks down on the dino, so the slab under it is hidden in every view: cut the hull at the tight
    # box's bottom, carve the cut hull's own silhouettes, and the slab comes back.
    cut = dataclasses.replace(hull, occupied=hull.occupied & (hull.centres()[..., 1] - 0.0005 >= tight[0, 1]))
    recarved = visual_hull(reproject_hull(cut, rig)[0], rig, box, 0.001)
    recarved_mm = float(recarved.bounds()[0][0, 0, 1] - tight[0, 1]) * 1000
    print(f"  the hull cut at the tight bottom, carved from its own silhouettes: min y off by {recarved_mm:.1f} mm")
    pick = [0, len(names) // 3, 2 * len(names) // 3]
    cv2.imwrite(str(out / "dino_hull.png"), overlay(images[pick], masks[pick], drawn[0, pick])[::2, ::2])
    return {"bounds": bounds[0].tolist(), "min_face_mm": diff[0].tolist(), "max_face_mm": diff[1].tolist(),
            "iou_per_view": iou(drawn, masks[None])[0].tolist(),
            "recarved_cut_min_y_mm": recarved_mm}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("out/real_hulls"))
    parser.add_argument("--background-frames", type=int, default=30)
    parser.add_argument("--frames", type=int, default=11)
    parser.add_argument("--voxel-m", type=float, default=0.02)
    args = parser.parse_args()
    if not DATA.exists():
        raise SystemExit(f"development data not found at {DATA}")
    args.out.mkdir(parents=True, exist_ok=True)
    report = {"utrecht": utrecht(args.out, args.background_frames, args.frames, args.voxel_m), "dino": dino(args.out)}
    (args.out / "report.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
