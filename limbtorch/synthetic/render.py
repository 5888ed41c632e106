"""Batched ray casting of rounded cones in torch: every pixel near each part, of every view and frame, at once.

A part is a rounded cone (two spheres and the cone tangent to both) in a local frame mapped to the world by
``origin + rotation @ diag(scale) @ p`` (``subject.Parts``). Rays come from ``CameraRig.rays``, so they undo the
lens distortion exactly as ``CameraRig.project`` applies it. Per frame and view only the pixels inside each
part's projected bounding box are traced against that part; the nearest hit per pixel wins, so
self-occlusion is exact.

References:
    Inigo Quilez, "Rounded cone - intersection" (iquilezles.org/articles/intersectors).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch.cameras import CameraRig
from limbtorch.synthetic.subject import Parts

__all__ = ["Hits", "intersect_rounded_cones", "pixel_rays", "trace"]

_RAY_GRID_PX = 4  # pixel rays are undistorted exactly every 4 px and interpolated in between (error ~1e-3 px)
_MARGIN_PX = 2  # culling shapes are grown by this much: projected corners miss the lens curvature a little


@dataclass(frozen=True)
class Hits:
    """The visible surface point of each covered pixel (M of them), in no particular order.

    frame: (M,) int64 index into the traced batch. view: (M,) int64 camera. pixel: (M,) int64 ``row * W + col``
    with W the padded width (``rig.max_image_size``). part: (M,) int64 index into ``PART_NAMES``.
    point: (M, 3) hit in the part's local frame before scaling (so the head is a unit sphere).
    normal: (M, 3) unit outward world normal.
    depth: (M,) distance from the camera centre, metres.
    """

    frame: Tensor
    view: Tensor
    pixel: Tensor
    part: Tensor
    point: Tensor
    normal: Tensor
    depth: Tensor


def pixel_rays(rig: CameraRig, step_px: int = _RAY_GRID_PX) -> Tensor:
    """(V, H*W, 3) unit world directions through every pixel centre of the padded frame.

    ``rig.rays`` (which undoes the lens distortion) is evaluated on a grid every ``step_px`` pixels and
    interpolated bilinearly in between: the undistortion map is smooth, so at 4 px spacing the interpolated rays
    reproject within ~1e-3 px of their pixel centres (``step_px=1`` traces every pixel exactly).
    """
    h, w = rig.max_image_size
    nh, nw = max(2, -(-(h - 1) // step_px) + 1), max(2, -(-(w - 1) // step_px) + 1)
    rows = torch.linspace(0, h - 1, nh, device=rig.device, dtype=rig.dtype)
    cols = torch.linspace(0, w - 1, nw, device=rig.device, dtype=rig.dtype)
    grid_r, grid_c = torch.meshgrid(rows, cols, indexing="ij")
    pix = torch.stack([grid_c, grid_r], -1).reshape(-1, 2)  # (nh*nw, 2) as (u, v)
    view = torch.arange(rig.num_views, device=rig.device).repeat_interleave(pix.shape[0])
    _, dirs = rig.rays(view, pix.repeat(rig.num_views, 1))  # (V*nh*nw, 3)
    grid = dirs.reshape(rig.num_views, nh, nw, 3).permute(0, 3, 1, 2)  # (V, 3, nh, nw)
    if (nh, nw) != (h, w):
        grid = torch.nn.functional.interpolate(grid, size=(h, w), mode="bilinear", align_corners=True)
    dirs = torch.nn.functional.normalize(grid, dim=1)  # (V, 3, H, W)
    return dirs.permute(0, 2, 3, 1).reshape(rig.num_views, h * w, 3).contiguous()


def intersect_rounded_cones(origin: Tensor, direction: Tensor, length: Tensor, r0: Tensor, r1: Tensor
                            ) -> tuple[Tensor, Tensor]:
    """First hit of rays with rounded cones between (0, 0, 0) (radius r0) and (0, 0, length) (radius r1).

    Args:
        origin: (N, 3) ray origins, outside the shapes.
        direction: (N, 3) unit ray directions.
        length: (N,) distance between the sphere centres, > |r0 - r1|.
        r0, r1: (N,) sphere radii.

    Returns:
        t: (N,) ray parameter of the first hit (> 0), ``inf`` on a miss.
        normal: (N, 3) unit outward normal at the hit (meaningless on a miss).
    """
    oz, dz = origin[:, 2], direction[:, 2]
    rr = r0 - r1
    m0 = length * length
    m1, m2 = length * oz, length * dz
    m3 = (direction * origin).sum(-1)
    m5 = (origin * origin).sum(-1)
    m6 = m3 - length * dz  # (o - b) . d
    m7 = m5 - 2 * length * oz + m0  # |o - b|^2
    d2 = m0 - rr * rr
    k2 = d2 - m2 * m2
    k1 = d2 * m3 - m1 * m2 + m2 * rr * r0
    k0 = d2 * m5 - m1 * m1 + 2 * m1 * rr * r0 - m0 * r0 * r0
    h = k1 * k1 - k0 * k2
    t_body = (-h.clamp_min(0).sqrt() - k1) / k2
    y = m1 - r0 * rr + t_body * m2
    on_body = (h >= 0) & (y > 0) & (y < d2) & (t_body > 0)
    h0 = m3 * m3 - m5 + r0 * r0
    h1 = m6 * m6 - m7 + r1 * r1
    inf = torch.full_like(m3, float("inf"))
    t0 = torch.where(h0 > 0, -m3 - h0.clamp_min(0).sqrt(), inf)
    t1 = torch.where(h1 > 0, -m6 - h1.clamp_min(0).sqrt(), inf)
    t_cap = torch.minimum(t0, t1)
    t = torch.where(on_body, t_body, torch.where(t_cap > 0, t_cap, inf))  # (N,)
    p = origin + torch.nan_to_num(t, posinf=0.0)[:, None] * direction  # (N, 3)
    axis_pt = torch.zeros_like(p)
    axis_pt[:, 2] = torch.where(t0 <= t1, 0.0, length)
    n_cap = p - axis_pt
    n_body = d2[:, None] * p
    n_body[:, 2] -= length * torch.where(on_body, y, 0.0)
    normal = torch.nn.functional.normalize(torch.where(on_body[:, None], n_body, n_cap), dim=-1)
    return t, normal


def _cells(parts: Parts, rig: CameraRig) -> tuple[Tensor, Tensor]:
    """Where each part can cover pixels, per frame and view.

    Each part lies inside an octagonal prism around its axis; the prism's 16 corners are projected. Their
    bounding box (grown by a margin) bounds the pixels to trace, and, by convexity, so does the 2D capsule around
    the projected axis with the corners' largest distance from it as radius.

    Returns:
        boxes: (B, V, P, 4) int64 pixel boxes (col0, row0, col1, row1), inclusive.
        capsules: (B, V, P, 6) float: axis start (u, v), axis vector (du, dv), 1 / |axis|^2, radius^2 (pixels);
            radius inf where the projection cannot be trusted (behind the camera, beyond the lens fold).
    """
    r = parts.radius.amax(-1) / math.cos(math.pi / 8)  # (B, P) circumradius of the octagon
    ang = torch.arange(8, device=r.device, dtype=r.dtype) * (math.pi / 4)
    ring = torch.stack([ang.cos(), ang.sin()], -1)  # (8, 2)
    z = torch.stack([-parts.radius[..., 0], parts.length + parts.radius[..., 1]], -1)  # (B, P, 2)
    xy = ring * r[..., None, None]  # (B, P, 8, 2)
    corners = torch.cat([xy[:, :, None].expand(-1, -1, 2, -1, -1),
                         z[:, :, :, None, None].expand(-1, -1, -1, 8, 1)], -1).flatten(2, 3)  # (B, P, 16, 3)
    axis = torch.zeros_like(corners[:, :, :2])
    axis[..., 2] = z  # (B, P, 2, 3) axis ends
    local = torch.cat([corners, axis], 2) * parts.scale[:, :, None, :]  # (B, P, 18, 3)
    world = parts.origin[:, :, None] + torch.einsum("bpij,bpkj->bpki", parts.rotation, local)  # (B, P, 18, 3)
    b, p = world.shape[:2]
    v = rig.num_views
    pts = world.reshape(b, p * 18, 3)
    pixels = rig.project(pts)[0].reshape(b, v, p, 18, 2)  # (B, V, P, 18, 2)
    x_cam = torch.einsum("vij,bnj->bvni", rig.R, pts) + rig.t[:, None]  # (B, V, P*18, 3)
    depth = x_cam[..., 2]
    radius = x_cam[..., :2].norm(dim=-1) / depth.clamp_min(1e-9)
    trusted = ((depth > 1e-3) & (radius < 0.95 * rig.valid_radius[:, None])).reshape(b, v, p, 18).all(-1)

    pc, start, end = pixels[..., :16, :], pixels[..., 16, :], pixels[..., 17, :]
    lo = pc.amin(3).floor() - _MARGIN_PX  # (B, V, P, 2)
    hi = pc.amax(3).ceil() + _MARGIN_PX
    size = rig.image_size.flip(-1).to(lo)[None, :, None]  # (1, V, 1, 2) as (W, H)
    lo = torch.where(trusted[..., None], lo, torch.zeros_like(lo)).clamp_min(0)
    hi = torch.where(trusted[..., None], hi, size - 1).minimum(size - 1)
    seg = end - start  # (B, V, P, 2)
    inv_len2 = 1 / seg.square().sum(-1).clamp_min(1e-9)
    rel = pc - start[..., None, :]  # (B, V, P, 16, 2)
    w = ((rel * seg[..., None, :]).sum(-1) * inv_len2[..., None]).clamp(0, 1)
    dist2 = (rel - w[..., None] * seg[..., None, :]).square().sum(-1).amax(-1)  # (B, V, P)
    rho2 = torch.where(trusted, (dist2.sqrt() + _MARGIN_PX).square(), torch.full_like(dist2, float("inf")))
    caps = torch.cat([start, seg, inv_len2[..., None], rho2[..., None]], -1)  # (B, V, P, 6)
    return torch.cat([lo, hi], -1).long(), caps


def trace(parts: Parts, rig: CameraRig, rays: Tensor) -> Hits:
    """Nearest visible part at every covered pixel of every view and frame.

    Args:
        parts: B frames of P parts (``body_parts``), rig dtype and device.
        rig: the V cameras.
        rays: (V, H*W, 3) pixel directions from ``pixel_rays(rig)``.

    Returns:
        ``Hits``, one per covered pixel.
    """
    b, p = parts.length.shape
    v = rig.num_views
    h_pad, w_pad = rig.max_image_size
    boxes, caps = _cells(parts, rig)  # (B, V, P, 4), (B, V, P, 6)
    width = (boxes[..., 2] - boxes[..., 0] + 1).clamp_min(0)
    height = (boxes[..., 3] - boxes[..., 1] + 1).clamp_min(0)
    counts = (width * height).flatten()  # (C,) pairs per cell, C = B*V*P
    cells = counts.numel()
    cell = torch.repeat_interleave(torch.arange(cells, device=counts.device), counts)  # (N,) pair -> cell

    # Union box of each (frame, view): a compact depth buffer for the nearest-hit search.
    seen = (counts > 0).reshape(b, v, p)
    big = torch.iinfo(torch.int64).max
    u0 = torch.where(seen, boxes[..., 0], big).amin(-1)  # (B, V)
    r0 = torch.where(seen, boxes[..., 1], big).amin(-1)
    uw = (torch.where(seen, boxes[..., 2], -1).amax(-1) - u0 + 1).clamp_min(0)
    area = uw * (torch.where(seen, boxes[..., 3], -1).amax(-1) - r0 + 1).clamp_min(0)  # (B, V)
    offset = torch.cumsum(area.flatten(), 0) - area.flatten()
    rep = lambda x: x[..., None].expand(b, v, p).flatten()  # noqa: E731 -- (B, V) -> per cell
    ints = torch.stack([torch.cumsum(counts, 0) - counts, boxes[..., 0].flatten(), boxes[..., 1].flatten(),
                        width.flatten().clamp_min(1), rep(offset.reshape(b, v) - r0 * uw - u0), rep(uw)],
                       -1)  # (C, 6): pair start, col0, row0, width, slot base, union width
    pi = ints.index_select(0, cell)  # (N, 6)
    local = torch.arange(cell.numel(), device=cell.device) - pi[:, 0]
    row_off = torch.div(local, pi[:, 3], rounding_mode="floor")
    col = pi[:, 1] + local - row_off * pi[:, 3]
    row = pi[:, 2] + row_off

    # Cull pixels outside each part's 2D capsule before the exact test.
    pc = caps.reshape(cells, 6).index_select(0, cell)  # (N, 6)
    du, dv = col.to(pc) - pc[:, 0], row.to(pc) - pc[:, 1]
    w = ((du * pc[:, 2] + dv * pc[:, 3]) * pc[:, 4]).clamp_(0, 1)
    inside = ((du - w * pc[:, 2]).square_() + (dv - w * pc[:, 3]).square_()) <= pc[:, 5]
    pair = inside.nonzero()[:, 0]  # (N',)
    cell, col, row, pi = cell[pair], col[pair], row[pair], pi[pair]

    bvp = torch.arange(cells, device=counts.device)
    fb, fp = bvp // (v * p), bvp % p
    inv = parts.rotation.transpose(-1, -2) / parts.scale[..., :, None]  # (B, P, 3, 3) world -> local
    rel = rig.centers[None, :, None] - parts.origin[:, None]  # (B, V, P, 3)
    o_cell = torch.einsum("bpij,bvpj->bvpi", inv, rel)  # (B, V, P, 3) camera centre, local frame
    floats = torch.cat([o_cell.reshape(cells, 3), inv[fb, fp].reshape(cells, 9), parts.length[fb, fp, None],
                        parts.radius[fb, fp]], -1)  # (C, 15)
    pf = floats.index_select(0, cell)  # (N', 15)
    pixel = row * w_pad + col  # (N',)
    dirs = rays.reshape(-1, 3).index_select(0, (cell // p % v) * (h_pad * w_pad) + pixel)  # (N', 3) world
    o = pf[:, 0:3]
    d_local = (pf[:, 3:12].reshape(-1, 3, 3) * dirs[:, None, :]).sum(-1)  # (N', 3)
    stretch = d_local.norm(dim=-1)  # (N',) local length of a unit world step
    d_unit = d_local / stretch[:, None]
    t_local, n_local = intersect_rounded_cones(o, d_unit, pf[:, 12], pf[:, 13], pf[:, 14])
    depth = t_local / stretch  # (N',) metres along the unit world ray

    # Nearest hit per pixel: scatter-min into the compact buffer; ties go to the last pair.
    slot = pi[:, 4] + row * pi[:, 5] + col
    hit = torch.isfinite(depth).nonzero()[:, 0]
    slot, d_hit = slot[hit], depth[hit]
    nearest = d_hit.new_full((int(area.sum()),), float("inf")).scatter_reduce_(0, slot, d_hit, "amin")
    win = d_hit == nearest[slot]
    best = torch.full_like(nearest, -1, dtype=torch.int64).scatter_reduce_(0, slot[win], hit[win], "amax")
    keep = hit[best[slot] == hit]  # (M,) one winner per pixel

    kc = cell[keep]
    kb, kp = kc // (v * p), kc % p
    point = o[keep] + t_local[keep, None] * d_unit[keep]  # (M, 3)
    normal = torch.einsum("mij,mj->mi", parts.rotation[kb, kp], n_local[keep] / parts.scale[kb, kp])
    return Hits(frame=kb, view=(kc // p) % v, pixel=pixel[keep], part=kp, point=point,
                normal=torch.nn.functional.normalize(normal, dim=-1), depth=depth[keep])
