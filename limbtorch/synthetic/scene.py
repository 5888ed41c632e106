"""The static studio: a ring of calibrated cameras, a textured room (tiled floor, walls with posters and a door,
ceiling) rendered once per camera, the lights, and a cheap hash noise for procedural textures.

World frame: z up, floor at z = 0, metres; the walking area is centred on the origin.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from limbtorch.cameras import CameraRig, look_at

__all__ = ["AMBIENT", "KEY_LIGHT", "FILL_LIGHT", "ROOM_HALF_M", "ROOM_HEIGHT_M", "hash01", "lighting", "make_rig",
           "render_scene"]

ROOM_HALF_M = 6.0  # the room spans [-6, 6] m in x and y
ROOM_HEIGHT_M = 4.0
KEY_LIGHT = (0.35, -0.45, 0.82)  # direction towards the key light (unit after normalising)
FILL_LIGHT = (-0.5, 0.6, 0.3)
AMBIENT = 0.42
_KEY, _FILL = 0.62, 0.18


def make_rig(views: int = 4, size: tuple[int, int] = (480, 640), *, radius_m: float = 4.6, height_m: float = 2.3,
             hfov_deg: float = 60.0, k1: float = -0.1, dtype: torch.dtype = torch.float64,
             device: torch.device | str | None = None) -> CameraRig:
    """V cameras on a ring around the walking area, above head height, looking at its centre.

    The ring is slightly irregular (azimuth, radius, height and aim alternate a little between cameras), as in
    a real studio; focal length from the horizontal field of view, principal point a few pixels off centre, mild
    barrel distortion ``k1`` (and k2 = 0.02 k1 ... small tangential terms).

    Args:
        views: number of cameras V >= 1.
        size: (H, W) image size in pixels.
        radius_m: ring radius, metres.
        height_m: camera height above the floor, metres.
        hfov_deg: horizontal field of view of the undistorted pinhole, degrees.
        k1: radial distortion coefficient.
        dtype: floating dtype of the rig.
        device: device of the rig.
    """
    if int(views) < 1:
        raise ValueError(f"views: expected a positive number of cameras, got {views}")
    h, w = int(size[0]), int(size[1])
    if h < 1 or w < 1:
        raise ValueError(f"size: expected positive (H, W), got {size}")
    i = torch.arange(int(views), dtype=torch.float64)
    alt = 1.0 - 2.0 * (i % 2)  # +1, -1, +1, ...
    azimuth = 2 * math.pi * i / views + math.radians(20.0) + math.radians(6.0) * alt
    radius = radius_m * (1 + 0.04 * alt)
    eye = torch.stack([radius * azimuth.cos(), radius * azimuth.sin(), height_m + 0.15 * alt], -1)  # (V, 3)
    target = torch.stack([0.15 * alt * azimuth.sin(), -0.15 * alt * azimuth.cos(), torch.full_like(i, 0.9)], -1)
    R, t = look_at(eye, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    f = (w / 2) / math.tan(math.radians(hfov_deg) / 2)
    K = torch.zeros(int(views), 3, 3, dtype=torch.float64)
    K[:, 0, 0] = f * (1 + 0.01 * alt)
    K[:, 1, 1] = f * (1 + 0.01 * alt)
    K[:, 0, 2] = (w - 1) / 2 + 0.006 * w * alt
    K[:, 1, 2] = (h - 1) / 2 - 0.008 * h * alt
    K[:, 2, 2] = 1.0
    dist = torch.stack([k1 * (1 + 0.1 * alt), 0.02 * k1 * torch.ones_like(i), 0.0005 * alt, -0.0003 * alt,
                        torch.zeros_like(i)], -1)
    names = tuple(f"cam{k}" for k in range(int(views)))

    def cast(x: Tensor) -> Tensor:
        return x.to(device=device, dtype=dtype)

    return CameraRig(cast(K), cast(dist), cast(R), cast(t), torch.tensor([h, w], dtype=torch.int64, device=device),
                     names)


def hash01(*coords: Tensor, salt: int = 0) -> Tensor:
    """Deterministic pseudo-random values in [0, 1) from integer coordinates (same shape as the inputs)."""
    x = torch.full_like(coords[0], (salt * 2654435761 + 97) & 0x7FFFFFFF, dtype=torch.int64)
    for k, c in enumerate(coords):
        x = (x ^ (c.long() * (73856093, 19349663, 83492791)[k % 3])) & 0x7FFFFFFF
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF
        x = x ^ (x >> 13)
    x = (x * 1103515245 + 12345) & 0x7FFFFFFF
    return (x >> 7).to(torch.float32) / float(1 << 24)


def lighting(normal: Tensor) -> Tensor:
    """(*,) Lambertian light factor for (*, 3) unit world normals: ambient + key + fill."""
    key = normal.new_tensor(KEY_LIGHT)
    fill = normal.new_tensor(FILL_LIGHT)
    key, fill = key / key.norm(), fill / fill.norm()
    return AMBIENT + _KEY * (normal @ key).clamp_min(0) + _FILL * (normal @ fill).clamp_min(0)


def _floor(x: Tensor, y: Tensor) -> Tensor:
    """(N, 3) albedo of the tiled floor at world (x, y)."""
    tile = 0.6
    ix, iy = torch.floor(x / tile), torch.floor(y / tile)
    fx, fy = x / tile - ix, y / tile - iy
    grout = (torch.minimum(fx, 1 - fx) < 0.012 / tile) | (torch.minimum(fy, 1 - fy) < 0.012 / tile)
    shade = 0.85 + 0.15 * hash01(ix, iy, salt=1).to(x)
    speck = 0.94 + 0.06 * hash01(torch.floor(x / 0.02), torch.floor(y / 0.02), salt=2).to(x)
    base = x.new_tensor([0.66, 0.62, 0.56])
    rug = (x.square() + y.square()).sqrt()
    rug_ring = (rug > 3.3) & (rug < 3.45)
    color = base * (shade * speck)[:, None]
    color = torch.where(grout[:, None], x.new_tensor([0.35, 0.34, 0.32]), color)
    return torch.where(rug_ring[:, None], x.new_tensor([0.55, 0.20, 0.16]) * speck[:, None], color)


def _wall(s: Tensor, z: Tensor, wall: Tensor) -> Tensor:
    """(N, 3) albedo of wall ``wall`` (0..3) at horizontal coordinate ``s`` along it and height ``z``."""
    paints = s.new_tensor([[0.80, 0.78, 0.70], [0.62, 0.70, 0.74], [0.78, 0.72, 0.62], [0.70, 0.74, 0.64]])
    color = paints[wall] * (0.96 + 0.04 * hash01(torch.floor(s / 0.05), torch.floor(z / 0.05), salt=3)
                            .to(s))[:, None]
    band = (z > 1.05) & (z < 1.12)
    color = torch.where(band[:, None], color * 0.75, color)
    # Posters: three per wall at fixed places, colours from the hash of (wall, slot).
    for k, centre in enumerate((-3.5, 0.4, 3.2)):
        half_w, bottom, top = 0.45 + 0.15 * k, 1.35, 2.25 + 0.1 * k
        inside = ((s - centre).abs() < half_w) & (z > bottom) & (z < top)
        frame = inside & (((s - centre).abs() > half_w - 0.04) | (z < bottom + 0.04) | (z > top - 0.04))
        hue = torch.stack([hash01(wall, torch.full_like(wall, k), salt=10 + c) for c in range(3)], -1).to(s)
        stripes = (torch.floor((z - bottom) / 0.18) % 2 == 0)[:, None]
        art = torch.where(stripes, hue * 0.85 + 0.1, hue * 0.4 + 0.05)
        color = torch.where(inside[:, None], torch.where(frame[:, None], s.new_tensor([0.1, 0.1, 0.1]), art), color)
    door = (wall == 1) & ((s - 1.9).abs() < 0.5) & (z < 2.1)
    color = torch.where(door[:, None], s.new_tensor([0.42, 0.27, 0.15]), color)
    skirting = z < 0.12
    return torch.where(skirting[:, None], s.new_tensor([0.22, 0.20, 0.19]), color)


def render_scene(rig: CameraRig, rays: Tensor) -> Tensor:
    """The lit empty room seen by every camera, linear RGB in [0, 1].

    Args:
        rig: the V cameras (inside the room).
        rays: (V, H*W, 3) pixel directions (``render.pixel_rays``), padded frame.

    Returns:
        (V, 3, H, W) float, the rig's dtype.
    """
    v = rig.num_views
    h, w = rig.max_image_size
    o = rig.centers[:, None].expand(-1, h * w, -1).reshape(-1, 3)  # (V*H*W, 3)
    d = rays.reshape(-1, 3)
    bound = o.new_tensor([ROOM_HALF_M, ROOM_HALF_M, ROOM_HEIGHT_M])
    low = o.new_tensor([-ROOM_HALF_M, -ROOM_HALF_M, 0.0])
    plane = torch.where(d > 0, bound, low)  # (N, 3) the plane each axis' ray heads for
    t_axis = torch.where(d.abs() > 1e-12, (plane - o) / d, torch.full_like(d, float("inf")))  # (N, 3)
    t, axis = t_axis.min(-1)  # (N,)
    p = o + t[:, None] * d  # (N, 3)
    positive = torch.gather(d, 1, axis[:, None])[:, 0] > 0
    normal = torch.zeros_like(p)
    normal.scatter_(1, axis[:, None], torch.where(positive, -1.0, 1.0)[:, None].to(p))
    # Walls: 0 (x = +6), 1 (y = +6), 2 (x = -6), 3 (y = -6); s runs along each wall.
    wall = torch.where(axis == 0, torch.where(positive, 0, 2), torch.where(positive, 1, 3))
    s = torch.where(axis == 0, p[:, 1], p[:, 0]) * torch.where(positive, 1.0, -1.0).to(p)
    albedo = _wall(s, p[:, 2], wall)
    albedo = torch.where((axis == 2)[:, None] & ~positive[:, None], _floor(p[:, 0], p[:, 1]), albedo)
    ceiling = (axis == 2) & positive
    panel = (torch.remainder(p[:, 0], 2.0) < 1.2) & (torch.remainder(p[:, 1], 2.0) < 0.6)
    albedo = torch.where(ceiling[:, None], torch.where(panel[:, None], p.new_tensor([1.0, 1.0, 0.97]),
                                                       p.new_tensor([0.75, 0.75, 0.73])), albedo)
    # A spotlight over the walking area, plus the lights' Lambertian term.
    spot = 0.75 + 0.35 * torch.exp(-(p[:, 0].square() + p[:, 1].square()) / (2 * 3.0**2))
    light = lighting(normal) * torch.where(axis == 2, spot, 0.8 + 0.2 * spot)
    color = (albedo * light[:, None]).clamp(0, 1)  # (N, 3)
    return color.reshape(v, h, w, 3).permute(0, 3, 1, 2).contiguous()  # (V, 3, H, W)
