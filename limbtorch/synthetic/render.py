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

from limbtorch import cameras
from limbtorch._check import check_shape
from limbtorch.cameras import CameraRig
from limbtorch.synthetic.subject import Parts

__all__ = ["Hits", "intersect_rounded_cones", "pixel_rays", "trace"]

_RAY_GRID_PX = 4  # pixel rays are undistorted exactly every 4 px and interpolated in between (error ~1e-3 px)
_MARGIN_PX = 0.5  # culling shapes are grown by this much (pixels): straight edges bend a little under distortion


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
    """(V, H*W, 3) unit world directions through every pixel centre of the padded frame: ``cameras.pixel_rays``
    every ``step_px`` pixels, interpolated in between (at 4 px within ~1e-3 px of the pixel centres;
    ``step_px=1`` traces every pixel exactly)."""
    directions, _ = cameras.pixel_rays(rig, step_px=step_px)  # (V, H, W, 3)
    return directions.reshape(rig.num_views, -1, 3)


def _unit(v: Tensor) -> Tensor:
    """(N, 3) rows scaled to unit length (elementwise, cheaper than a norm reduction over 3 values)."""
    n2 = v[:, 0].square() + v[:, 1].square() + v[:, 2].square()
    return v * n2.clamp_min(1e-30).rsqrt()[:, None]


def _cone_terms(o: Tensor, length: Tensor, r0: Tensor, r1: Tensor) -> Tensor:
    """(7, *) per-shape terms of the rounded-cone test that do not depend on the ray direction.

    Rows: length, d2 = L^2 - (r0 - r1)^2, e = (r0 - r1) r0 - L o_z, k0, c0 = r0^2 - |o|^2, c1 = r1^2 - |o - b|^2,
    and 0 (padding); ``o`` is (*, 3) the ray origin in the shape's frame (inputs broadcast).
    """
    oz = o[..., 2]
    m5 = o.square().sum(-1)
    rr = r0 - r1
    m0 = length * length
    m1 = length * oz
    d2 = m0 - rr * rr
    k0 = d2 * m5 - m1 * m1 + 2 * m1 * rr * r0 - m0 * r0 * r0
    m7 = m5 - 2 * m1 + m0
    return torch.stack(torch.broadcast_tensors(length, d2, rr * r0 - m1, k0, r0 * r0 - m5, r1 * r1 - m7,
                                               torch.zeros_like(m5)))


def _hit_distance(o: Tensor, d: Tensor, terms: Tensor) -> Tensor:
    """(N,) first-hit ray parameter (inf on a miss) from origins (3, N), unit directions (3, N), terms (7, N)."""
    length, d2, e, k0, c0, c1 = terms[:6]
    m3 = o[0] * d[0] + o[1] * d[1] + o[2] * d[2]
    m2 = length * d[2]
    k2 = d2 - m2 * m2
    k1 = d2 * m3 + m2 * e
    h = k1 * k1 - k0 * k2
    t_body = (-h.clamp_min(0).sqrt_() - k1).div_(k2)
    y = t_body * m2 - e
    on_body = (h >= 0) & (y > 0) & (y < d2) & (t_body > 0)
    inf = torch.full_like(m3, float("inf"))
    h0 = m3 * m3 + c0
    t0 = torch.where(h0 > 0, -m3 - h0.clamp_min(0).sqrt_(), inf)
    m6 = m3 - m2
    h1 = m6 * m6 + c1
    t1 = torch.where(h1 > 0, -m6 - h1.clamp_min(0).sqrt_(), inf)
    t_cap = torch.minimum(t0, t1)
    return torch.where(on_body, t_body, torch.where(t_cap > 0, t_cap, inf))


def rounded_cone_normals(point: Tensor, length: Tensor, r0: Tensor, r1: Tensor) -> Tensor:
    """(N, 3) unit outward normals at points (N, 3) on rounded cones (gradient of the signed distance)."""
    radial = (point[:, 0].square() + point[:, 1].square()).sqrt()
    b = (r0 - r1) / length
    a = (1 - b * b).clamp_min(0).sqrt()
    k = -b * radial + a * point[:, 2]
    end = torch.zeros_like(point)
    end[:, 2] = torch.where(k > a * length, length, 0.0)
    n_cap = point - end
    unit_xy = point[:, :2] / radial.clamp_min(1e-12)[:, None]
    n_body = torch.cat([a[:, None] * unit_xy, b[:, None]], -1)
    body = (k >= 0) & (k <= a * length)
    return _unit(torch.where(body[:, None], n_body, n_cap))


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
    dims = check_shape(origin, "N 3", "origin")
    check_shape(direction, "N 3", "direction", dims)
    for name, x in (("length", length), ("r0", r0), ("r1", r1)):
        check_shape(x, "N", name, dims)
    t = _hit_distance(origin.T, direction.T, _cone_terms(origin, length, r0, r1))
    point = origin + torch.nan_to_num(t, posinf=0.0)[:, None] * direction
    return t, rounded_cone_normals(point, length, r0, r1)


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
    check_shape(rays, f"{v} {h_pad * w_pad} 3", "rays")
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
    view = torch.arange(cells, device=counts.device) // p % v  # (C,)
    per_cell = lambda x: x[..., None].expand(b, v, p).flatten()  # noqa: E731 -- (B, V) -> (C,)
    ints = torch.stack([torch.cumsum(counts, 0) - counts, boxes[..., 0].flatten(), boxes[..., 1].flatten(),
                        width.flatten().clamp_min(1), per_cell(offset.reshape(b, v) - r0 * uw - u0), per_cell(uw),
                        view * (h_pad * w_pad)])  # (7, C): pair start, col0, row0, width, slot base, union w, ray base
    pi = ints.index_select(1, cell)  # (7, N)
    local = torch.arange(cell.numel(), device=cell.device) - pi[0]
    row_off = torch.div(local, pi[3], rounding_mode="floor")
    col = pi[1] + local - row_off * pi[3]
    row = pi[2] + row_off

    # Cull pixels outside each part's 2D capsule before the exact test.
    pc = caps.reshape(cells, 6).T.contiguous().index_select(1, cell)  # (6, N)
    du, dv = col.to(pc) - pc[0], row.to(pc) - pc[1]
    w = ((du * pc[2] + dv * pc[3]) * pc[4]).clamp_(0, 1)
    inside = ((du - w * pc[2]).square_() + (dv - w * pc[3]).square_()) <= pc[5]
    pair = inside.nonzero()[:, 0]  # (N',)
    cell, col, row = cell.index_select(0, pair), col.index_select(0, pair), row.index_select(0, pair)
    pi = ints[4:].index_select(1, cell)  # (3, N'): slot base, union width, ray base

    # Exact test in each part's local frame; per-cell terms gathered as rows.
    inv = parts.rotation.transpose(-1, -2) / parts.scale[..., :, None]  # (B, P, 3, 3) world -> local
    rel = rig.centers[None, :, None] - parts.origin[:, None]  # (B, V, P, 3)
    o_cell = torch.einsum("bpij,bvpj->bvpi", inv, rel)  # (B, V, P, 3) camera centre, local frame
    terms = _cone_terms(o_cell, parts.length[:, None], parts.radius[:, None, :, 0], parts.radius[:, None, :, 1])
    mats = inv[:, None].expand(b, v, p, 3, 3).reshape(b, v, p, 9).permute(3, 0, 1, 2)  # (9, B, V, P)
    table = torch.cat([o_cell.permute(3, 0, 1, 2), mats, terms]).reshape(19, cells)  # (19, C)
    pf = table.index_select(1, cell)  # (19, N')
    pixel = row * w_pad + col  # (N',)
    ray = rays.reshape(-1, 3).T.contiguous().index_select(1, pi[2] + pixel)  # (3, N') world
    m = pf[3:12]
    d = torch.stack([m[0] * ray[0] + m[1] * ray[1] + m[2] * ray[2], m[3] * ray[0] + m[4] * ray[1] + m[5] * ray[2],
                     m[6] * ray[0] + m[7] * ray[1] + m[8] * ray[2]])  # (3, N') local, not unit
    inv_stretch = d.square().sum(0).rsqrt_()  # (N',) 1 / local length of a unit world step
    d.mul_(inv_stretch)
    t_local = _hit_distance(pf[0:3], d, pf[12:19])  # (N',)
    depth = t_local * inv_stretch  # (N',) metres along the unit world ray

    # Nearest hit per pixel: scatter-min into the compact buffer; ties go to the last pair.
    slot = pi[0] + row * pi[1] + col
    hit = torch.isfinite(depth).nonzero()[:, 0]
    slot, d_hit = slot.index_select(0, hit), depth.index_select(0, hit)
    nearest = d_hit.new_full((int(area.sum()),), float("inf")).scatter_reduce_(0, slot, d_hit, "amin")
    win = (d_hit == nearest.index_select(0, slot)).nonzero()[:, 0]
    best = torch.full_like(nearest, -1, dtype=torch.int64).scatter_reduce_(0, slot.index_select(0, win),
                                                                         hit.index_select(0, win), "amax")
    keep = hit.index_select(0, (best.index_select(0, slot) == hit).nonzero()[:, 0])  # (M,) one winner per pixel

    kc = cell.index_select(0, keep)
    kb, kp = kc // (v * p), kc % p
    point = (pf[0:3].index_select(1, keep) + t_local.index_select(0, keep) * d.index_select(1, keep)).T  # (M, 3)
    fp = kb * p + kp
    length = parts.length.flatten().index_select(0, fp)
    radius = parts.radius.reshape(-1, 2).index_select(0, fp)
    n_local = rounded_cone_normals(point, length, radius[:, 0], radius[:, 1])
    rot = parts.rotation.reshape(-1, 3, 3).index_select(0, fp)
    normal = torch.einsum("mij,mj->mi", rot, n_local / parts.scale.reshape(-1, 3).index_select(0, fp))
    return Hits(frame=kb, view=(kc // p) % v, pixel=pixel.index_select(0, keep), part=kp, point=point,
                normal=_unit(normal), depth=depth.index_select(0, keep))
