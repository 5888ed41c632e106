"""Pictures: proposals drawn as projected tapered cylinders (Bhatia et al. 2004, Figs. 5-6), silhouettes over
frames, and mean / eigen images per limb (Fig. 1). Everything returns or writes uint8 RGB images; drawing loops
over proposals are fine here (the edge of the library, not the detection path).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from limbtorch._check import check_count
from limbtorch.body import limb
from limbtorch.cameras import CameraRig
from limbtorch.eigen import EigenModel
from limbtorch.proposals import Proposals

__all__ = ["cylinder_outline", "draw_proposals", "draw_masks", "eigen_figure", "mosaic", "write_png"]

_RING = 16  # points per end circle of a drawn cylinder


def cylinder_outline(centre: Tensor, axis: Tensor, length_m: float, radii_m: tuple[float, float]) -> Tensor:
    """(N, 2 * _RING, 3) surface points of tapered cylinders: rings at the proximal and distal ends.

    Args:
        centre: (N, 3) limb centres; axis: (N, 3) unit axes proximal -> distal.
        length_m: proximal-distal length; radii_m: (proximal, distal) radius.
    """
    helper = torch.where((axis[:, 2].abs() < 0.9)[:, None], axis.new_tensor([0.0, 0, 1]), axis.new_tensor([1.0, 0, 0]))
    u = torch.nn.functional.normalize(torch.linalg.cross(axis, helper), dim=-1)
    v = torch.linalg.cross(axis, u)
    ang = torch.linspace(0, 2 * np.pi, _RING + 1, dtype=centre.dtype, device=centre.device)[:-1]
    ring = ang.cos()[:, None, None] * u + ang.sin()[:, None, None] * v  # (R, N, 3)
    prox = centre - axis * length_m / 2 + radii_m[0] * ring
    dist = centre + axis * length_m / 2 + radii_m[1] * ring
    return torch.cat([prox, dist]).permute(1, 0, 2)  # (N, 2R, 3)


def draw_proposals(frames: Tensor, rig: CameraRig, proposals: Proposals, frame: int = 0, *, top: int = 5,
                   thickness: int = 1) -> list[np.ndarray]:
    """Each view of one frame with every limb's top proposals drawn as projected tapered cylinders.

    Args:
        frames: (B, V, 3, H, W) uint8 the proposals came from.
        rig: the cameras.
        proposals: (B, L, K) proposals.
        frame: which frame b to draw.
        top: proposals drawn per limb (the best one thicker).

    Returns:
        V images (H_v, W_v, 3) uint8 RGB.
    """
    views = [np.ascontiguousarray(frames[frame, v, :, :h, :w].permute(1, 2, 0).cpu().numpy())
             for v, (h, w) in enumerate(rig.sizes)]
    for li, name in enumerate(proposals.limbs):
        spec = limb(name)
        keep = proposals.valid[frame, li, :top]
        centre = proposals.position[frame, li, :top][keep].to(rig.dtype)
        axis = proposals.axis[frame, li, :top][keep].to(rig.dtype)
        if centre.shape[0] == 0:
            continue
        pts = cylinder_outline(centre, axis, spec.length_m, (spec.radius_proximal_m, spec.radius_distal_m))
        pixels, _, valid = rig.project(pts.to(rig.device))  # (K, V, 2R, 2)
        for k in range(centre.shape[0] - 1, -1, -1):  # best drawn last, on top
            for v, img in enumerate(views):
                if not bool(valid[k, v].any()):
                    continue
                hull = cv2.convexHull(pixels[k, v][valid[k, v]].cpu().numpy().astype(np.float32))
                cv2.polylines(img, [np.round(hull).astype(np.int32)], True, spec.color,
                              thickness + (1 if k == 0 else 0), cv2.LINE_AA)
    return views


def draw_masks(frames: Tensor, masks: Tensor, rig: CameraRig, frame: int = 0,
               color: tuple[int, int, int] = (255, 0, 0)) -> list[np.ndarray]:
    """Each view of one frame with its (B, V, H, W) silhouette tinted in ``color`` and outlined."""
    out = []
    for v, (h, w) in enumerate(rig.sizes):
        img = frames[frame, v, :, :h, :w].permute(1, 2, 0).cpu().numpy().astype(np.float32)
        m = masks[frame, v, :h, :w].cpu().numpy()
        img[m] = 0.6 * img[m] + 0.4 * np.array(color, np.float32)
        img = np.ascontiguousarray(img.astype(np.uint8))
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, color, 1)
        out.append(img)
    return out


def eigen_figure(models: dict[str, EigenModel], views: int, channels: int, size_px: tuple[int, int], *,
                 components: int = 3, scale: int = 4) -> np.ndarray:
    """Fig. 1: per limb (rows), the mean image and the first eigen images, each a strip of the V views.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    h, w = size_px
    rows = []
    for name, model in models.items():
        tiles = [model.mean] + [model.basis[:, i] for i in range(min(components, model.num_components))]
        strips = []
        for tile in tiles:
            x = tile.detach().cpu().float().reshape(views, channels, h, w)
            x = (x - x.min()) / (x.max() - x.min()).clamp_min(1e-12)
            strip = _rgb(torch.cat(list(x), dim=-1))  # (h, V*w, 3)
            strip = cv2.resize(strip, (strip.shape[1] * scale, h * scale), interpolation=cv2.INTER_NEAREST)
            strips.append(np.pad(strip, ((4, 4), (4, 4), (0, 0)), constant_values=255))
        row = np.concatenate(strips, axis=1)
        label = np.full((row.shape[0], 150, 3), 255, np.uint8)
        cv2.putText(label, name, (4, row.shape[0] // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
        rows.append(np.concatenate([label, row], axis=1))
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows])


def _rgb(x: Tensor) -> np.ndarray:
    img = (x.clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy()
    return np.repeat(img, 3, axis=2) if img.shape[2] == 1 else img


def mosaic(images: list[np.ndarray], columns: int = 2) -> np.ndarray:
    """Tile RGB images of possibly different sizes into one (rows x columns) image, padded with black."""
    if not images:
        raise ValueError("images: expected at least one image, got none")
    check_count(columns, "columns")
    bad = [np.shape(i) for i in images if not isinstance(i, np.ndarray) or i.ndim != 3 or i.shape[2] != 3]
    if bad:
        raise ValueError(f"images: expected (H, W, 3) RGB arrays, got shapes {bad[:3]}")
    h = max(i.shape[0] for i in images)
    w = max(i.shape[1] for i in images)
    tiles = [np.pad(i, ((0, h - i.shape[0]), (0, w - i.shape[1]), (0, 0))) for i in images]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % columns)
    return np.concatenate([np.concatenate(tiles[r:r + columns], axis=1) for r in range(0, len(tiles), columns)])


def write_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB uint8 image as PNG (creating the folder); returns the path."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"path: expected a .png file name, got {path}")
    if path.is_dir():
        raise ValueError(f"path: {path} is a folder; expected a .png file name")
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3 \
            or 0 in image.shape:
        shape = getattr(image, "shape", None)
        raise ValueError(f"image: expected a non-empty (H, W, 3) uint8 RGB array, got {type(image).__name__} "
                         f"{getattr(image, 'dtype', '')} {tuple(shape) if shape is not None else ''}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
        raise ValueError(f"{path}: could not write the image")
    return path
