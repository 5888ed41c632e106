"""Pictures: proposals drawn as projected tapered cylinders (Bhatia et al. 2004, Figs. 5-6), silhouettes over
frames, and mean / eigen images per limb (Fig. 1). Everything returns or writes uint8 RGB images; drawing loops
over proposals are fine here (the edge of the library, not the detection path).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from limbtorch._check import check_count, check_shape
from limbtorch.body import BONES, limb
from limbtorch.cameras import CameraRig
from limbtorch.carving import Hull
from limbtorch.eigen import EigenModel
from limbtorch.io import atomic_file
from limbtorch.proposals import Proposals

__all__ = ["cylinder_outline", "draw_joints", "draw_masks", "draw_overlay", "draw_proposals", "eigen_figure", "mosaic",
           "proposals_panel", "reproject_hull", "write_png", "write_video"]

_RING = 16  # points per end circle of a drawn cylinder
_HULL_CHUNK_POINTS = 1 << 16  # voxel corners projected at a time by reproject_hull (bounds the memory)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_SHOWN_BLACK = (90, 90, 90)  # the head's black (the paper's colour) where it is drawn on black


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


def draw_joints(views: Sequence[np.ndarray], rig: CameraRig, joints: Tensor, names: Sequence[str]) -> list[np.ndarray]:
    """Joints (J, 3) (world frame, metres, NaN = missing) projected onto V images (H_v, W_v, 3) uint8 RGB: bones of
    ``body.BONES`` as white lines, joints as red dots. Returns new images; joints named otherwise than
    ``body.JOINT_NAMES`` are drawn as dots only."""
    if len(views) != rig.num_views:
        raise ValueError(f"views: expected {rig.num_views} images (one per camera), got {len(views)}")
    check_shape(joints, f"{len(names)} 3", "joints")
    pixels, _, valid = rig.project(joints.to(device=rig.device, dtype=rig.dtype))  # (V, J, 2), (V, J)
    pix, ok = np.round(pixels.cpu().numpy()).astype(np.int64), valid.cpu().numpy()
    index = {n: i for i, n in enumerate(names)}
    bones = [(index[a], index[b]) for a, b in BONES if a in index and b in index]
    out = []
    for v, image in enumerate(views):  # drawing, at the edge: loops over views and joints are fine
        img = np.ascontiguousarray(image).copy()
        size = max(1, round(img.shape[1] / 320))  # line width; dots of radius 1 (96 px wide) to 3 (640)
        for a, b in bones:
            if ok[v, a] and ok[v, b]:
                cv2.line(img, tuple(map(int, pix[v, a])), tuple(map(int, pix[v, b])), (255, 255, 255), size,
                         cv2.LINE_AA)
        for j in np.flatnonzero(ok[v]):
            cv2.circle(img, tuple(map(int, pix[v, j])), max(1, round(img.shape[1] / 200)), (255, 40, 40), -1,
                       cv2.LINE_AA)
        out.append(img)
    return out


def draw_overlay(frames: Tensor, rig: CameraRig, proposals: Proposals, frame: int = 0, *, top: int = 5,
                 number: int | None = None, columns: int = 2) -> np.ndarray:
    """One frame for a video (Fig. 5): every view in a mosaic with each limb's best proposal drawn as a projected
    tapered cylinder in the limb's colour, its next ``top - 1`` as faint dots at their projected centres, the camera
    names, and a strip below with the frame number and each limb's best log ratio.

    Args:
        frames: (B, V, 3, H, W) uint8 the proposals came from.
        rig: the cameras.
        proposals: (B, L, K) proposals.
        frame: which frame b to draw; ``number``: the frame number written (default b).
        top: proposals shown per limb (the best drawn, the others marked).
        columns: views per mosaic row.

    Returns:
        (H', W', 3) uint8 RGB.
    """
    check_count(top, "top")
    views = draw_proposals(frames, rig, proposals, frame, top=1, thickness=2)
    k = min(top, proposals.valid.shape[-1])
    pixels, _, ok = rig.project(proposals.position[frame, :, 1:k].reshape(-1, 3).to(rig.device, rig.dtype))
    ok = ok & proposals.valid[frame, :, 1:k].reshape(1, -1).to(ok.device)  # (V, L*(k-1))
    pix = np.round(pixels.cpu().numpy()).astype(np.int64)
    colors = [limb(n).color for n in proposals.limbs for _ in range(k - 1)]
    for v, img in enumerate(views):
        marks = img.copy()
        for i in np.flatnonzero(ok[v].cpu().numpy()):
            cv2.circle(marks, tuple(map(int, pix[v, i])), max(2, img.shape[1] // 120), colors[i], -1, cv2.LINE_AA)
        cv2.addWeighted(marks, 0.45, img, 0.55, 0, dst=img)  # faint: 45 % of the mark over the image
        cv2.putText(img, rig.names[v], (4, 12), _FONT, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    image = mosaic(views, columns)
    best = proposals.log_ratio[frame, :, 0].tolist()
    valid = proposals.valid[frame, :, 0].tolist()
    entries = [(f"frame {frame if number is None else number}", None)] + [
        (f"{n} {s:.1f}" if ok_ else f"{n} -", limb(n).color) for n, s, ok_ in zip(proposals.limbs, best, valid,
                                                                                    strict=True)]
    return np.concatenate([image, _label_strip(entries, image.shape[1])])


def _label_strip(entries: list[tuple[str, tuple[int, int, int] | None]], width: int) -> np.ndarray:
    """A dark strip of labels, each after a swatch of its colour (None: no swatch), as many per row as fit."""
    cell, row_h = 150, 16
    per_row = max(1, width // cell)
    rows = -(-len(entries) // per_row)
    strip = np.full((rows * row_h + 4, width, 3), 32, np.uint8)
    for i, (text, color) in enumerate(entries):
        x, y = (i % per_row) * cell + 4, (i // per_row) * row_h + 14
        if color is not None:
            cv2.rectangle(strip, (x, y - 9), (x + 9, y), _SHOWN_BLACK if color == (0, 0, 0) else color, -1)
            x += 13
        cv2.putText(strip, text, (x, y), _FONT, 0.38, (235, 235, 235), 1, cv2.LINE_AA)
    return strip


def proposals_panel(proposals: Proposals, frame: int = 0, *, size_px: tuple[int, int] = (480, 480), top: int = 5,
                    centre_m: Sequence[float] | None = None, span_m: float = 2.0) -> np.ndarray:
    """A 3D view of one frame's proposals (matplotlib, an optional dependency): each limb's best as a segment of
    its nominal length along its axis, in the limb's colour, the next ``top - 1`` centres as faint dots; a cube of
    side ``span_m`` about ``centre_m`` (default the best proposals' mean), z up.

    Returns:
        (H, W, 3) uint8 RGB, (H, W) = ``size_px``.
    """
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError("the 3D panel needs matplotlib: pip install matplotlib") from err
    check_count(top, "top")
    pos, axis = proposals.position[frame].double().cpu(), proposals.axis[frame].double().cpu()  # (L, K, 3)
    valid = proposals.valid[frame].cpu()
    if centre_m is None:
        centre_m = pos[:, 0][valid[:, 0]].mean(0).tolist() if bool(valid[:, 0].any()) else [0.0, 0.0, 1.0]
    fig = Figure(figsize=(size_px[1] / 100, size_px[0] / 100), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    for li, name in enumerate(proposals.limbs):  # drawing: a loop over limbs
        color = np.asarray(limb(name).color) / 255
        if bool(valid[li, 0]):
            ends = torch.stack([pos[li, 0] - axis[li, 0] * limb(name).length_m / 2,
                                pos[li, 0] + axis[li, 0] * limb(name).length_m / 2]).numpy()
            ax.plot(ends[:, 0], ends[:, 1], ends[:, 2], color=color, linewidth=3)
        rest = pos[li, 1:top][valid[li, 1:top]].numpy()
        ax.scatter(rest[:, 0], rest[:, 1], rest[:, 2], color=color, alpha=0.3, s=8)
    for i, set_lim in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
        set_lim(centre_m[i] - span_m / 2, centre_m[i] + span_m / 2)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    fig.canvas.draw()
    return np.ascontiguousarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])


def write_video(path: str | Path, images: Iterable[np.ndarray], fps: float = 25.0) -> tuple[Path, int]:
    """Write RGB uint8 images (each (H, W, 3), all of the first one's size) as an MPEG-4 video (OpenCV's
    ``VideoWriter``, fourcc mp4v) atomically: into a temporary file beside ``path``, renamed at the end, removed
    on any error (an interruption leaves nothing). Odd sizes are padded to even. Returns the path and the frame
    count."""
    path = Path(path)
    if path.suffix.lower() not in (".mp4", ".avi", ".mov"):
        raise ValueError(f"path: expected a .mp4 (or .avi, .mov) file name, got {path}")
    if not math.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps: expected a positive frame rate, got {fps}")
    path.parent.mkdir(parents=True, exist_ok=True)
    count, writer = 0, None
    with atomic_file(path, suffix=path.suffix) as tmp:
        try:
            for image in images:
                if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.shape[2:] != (3,):
                    raise ValueError(f"images: expected (H, W, 3) uint8 RGB arrays, got {type(image).__name__} "
                                     f"{getattr(image, 'dtype', '')} {getattr(image, 'shape', '')}")
                if writer is None:
                    shape = image.shape
                    size = (shape[1] + shape[1] % 2, shape[0] + shape[0] % 2)  # (W, H), even
                    writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
                    if not writer.isOpened():
                        raise ValueError(f"{path}: OpenCV cannot write an mp4v video here")
                elif image.shape != shape:
                    raise ValueError(f"images: every image must be {shape}, got {image.shape} at image {count}")
                padded = np.pad(image, ((0, size[1] - shape[0]), (0, size[0] - shape[1]), (0, 0)))
                writer.write(cv2.cvtColor(padded, cv2.COLOR_RGB2BGR))
                count += 1
        finally:
            if writer is not None:
                writer.release()
        if count == 0:
            raise ValueError("images: expected at least one image, got none")
    return path, count


def eigen_figure(models: dict[str, EigenModel], views: int, channels: int, size_px: tuple[int, int], *,
                 components: int = 3, scale: int = 4, silhouette: bool = False) -> np.ndarray:
    """Fig. 1: per limb (rows), the mean image and the first eigen images, each a strip of the V views.

    ``channels``: the image's (1 grey, 3 RGB); ``silhouette``: the crops also hold a silhouette channel
    (``DetectorConfig.silhouette_channel``), drawn in grey under the image's strip.

    Returns:
        (H, W, 3) uint8 RGB.
    """
    h, w = size_px
    rows = []
    for name, model in models.items():
        tiles = [model.mean] + [model.basis[:, i] for i in range(min(components, model.num_components))]
        strips = []
        for tile in tiles:
            x = tile.detach().cpu().float().reshape(views, channels + silhouette, h, w)
            parts = [x[:, :channels]] + ([x[:, channels:]] if silhouette else [])
            strip = np.concatenate([_rgb(torch.cat(list(_unit(part)), dim=-1)) for part in parts])  # (h*, V*w, 3)
            strip = cv2.resize(strip, (strip.shape[1] * scale, strip.shape[0] * scale),
                               interpolation=cv2.INTER_NEAREST)
            strips.append(np.pad(strip, ((4, 4), (4, 4), (0, 0)), constant_values=255))
        row = np.concatenate(strips, axis=1)
        label = np.full((row.shape[0], 150, 3), 255, np.uint8)
        cv2.putText(label, name, (4, row.shape[0] // 2 + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
        rows.append(np.concatenate([label, row], axis=1))
    width = max(r.shape[1] for r in rows)
    return np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows])


def _unit(x: Tensor) -> Tensor:
    """x scaled to [0, 1] by its own minimum and maximum."""
    return (x - x.min()) / (x.max() - x.min()).clamp_min(1e-12)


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


def reproject_hull(hull: Hull, rig: CameraRig) -> Tensor:
    """Silhouettes of the hull in every view: each voxel drawn as the bounding rectangle of its projected cube.

    Only surface voxels are drawn (occupied with an empty 26-neighbour, or at the grid border): from a camera
    outside the grid they hide the interior. A voxel covers the pixels whose centres lie inside the bounding
    rectangle of its 8 projected corners, and always the pixel of its centre; a corner that is not validly
    projected (behind the camera, beyond the distortion's fold) leaves only the centre pixel.

    Args:
        hull: a ``Hull`` (B, X, Y, Z).
        rig: the V cameras.

    Returns:
        (B, V, H, W) bool, (H, W) = ``rig.max_image_size``.
    """
    if not isinstance(hull, Hull):
        raise TypeError(f"hull: expected a Hull, got {type(hull).__name__}")
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    occ = hull.occupied.to(rig.device)
    n_views, (h, w) = rig.num_views, rig.max_image_size
    x = torch.nn.functional.pad(occ.to(torch.float32)[:, None], (1, 1, 1, 1, 1, 1))  # (B, 1, X+2, Y+2, Z+2)
    interior = -torch.nn.functional.max_pool3d(-x, 3, stride=1)[:, 0] > 0.5  # (B, X, Y, Z) all 27 occupied
    surface = (occ & ~interior).nonzero()  # (M, 4) frame, i, j, k (ragged: a picture helper)
    out = torch.zeros(occ.shape[0], n_views, h, w, dtype=torch.bool, device=rig.device)
    if surface.shape[0] == 0:
        return out
    origin = hull.origin.to(device=rig.device, dtype=rig.dtype)
    corner = torch.tensor([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], device=rig.device,
                          dtype=rig.dtype)  # (8, 3)
    grid = torch.cat([corner, corner.new_full((1, 3), 0.5)])  # (9, 3): corners, then the centre
    per = max(1, _HULL_CHUNK_POINTS // 9)
    for s in range(0, surface.shape[0], per):  # memory chunks
        vox = surface[s:s + per]
        pts = origin + (vox[:, None, 1:].to(rig.dtype) + grid) * hull.voxel_m  # (m, 9, 3)
        pixels, _, ok = rig.project(pts.reshape(-1, 3), within_image=False)  # (V, m*9, 2), (V, m*9)
        u, v = (p.t().reshape(-1, 9, n_views) for p in pixels.unbind(-1))  # (m, 9, V) each
        ok = ok.t().reshape(-1, 9, n_views)
        good = ok[:, :8].all(1)  # (m, V) every corner projected
        inf = torch.full_like(u[:, :8], math.inf)
        lo_u = torch.where(good, torch.where(ok[:, :8], u[:, :8], inf).amin(1).ceil(), 1.0)  # (m, V) pixel cols
        hi_u = torch.where(good, torch.where(ok[:, :8], u[:, :8], -inf).amax(1).floor(), 0.0)
        lo_v = torch.where(good, torch.where(ok[:, :8], v[:, :8], inf).amin(1).ceil(), 1.0)
        hi_v = torch.where(good, torch.where(ok[:, :8], v[:, :8], -inf).amax(1).floor(), 0.0)
        size = rig.image_size.to(u.dtype)
        lo_u, lo_v = lo_u.clamp(0, None), lo_v.clamp(0, None)
        hi_u, hi_v = torch.minimum(hi_u, size[:, 1] - 1), torch.minimum(hi_v, size[:, 0] - 1)
        base = (vox[:, 0, None] * n_views + torch.arange(n_views, device=rig.device)) * (h * w)  # (m, V)
        span = int(max(float((hi_u - lo_u).amax()), float((hi_v - lo_v).amax()), 0.0)) + 1
        steps = torch.arange(span, device=rig.device, dtype=u.dtype)
        sub = max(1, _HULL_CHUNK_POINTS * 16 // (n_views * span * span))
        for t in range(0, vox.shape[0], sub):  # memory chunks (voxels near a camera cover many pixels)
            cols = lo_u[t:t + sub, :, None, None] + steps[None, :]  # (m', V, 1, k)
            rows = lo_v[t:t + sub, :, None, None] + steps[:, None]  # (m', V, k, 1)
            inside = (cols <= hi_u[t:t + sub, :, None, None]) & (rows <= hi_v[t:t + sub, :, None, None])
            flat = base[t:t + sub, :, None, None] + rows.long() * w + cols.long()  # (m', V, k, k)
            out.view(-1)[flat[inside]] = True
        centre = torch.where(ok[:, 8], (v[:, 8] + 0.5).floor() * w + (u[:, 8] + 0.5).floor(), 0.0).long()
        col, row = (u[:, 8] + 0.5).floor(), (v[:, 8] + 0.5).floor()  # (m, V) the centre's nearest pixel
        inside_c = ok[:, 8] & (col >= 0) & (row >= 0) & (col < size[:, 1]) & (row < size[:, 0])
        out.view(-1)[(base + centre)[inside_c]] = True
    return out
