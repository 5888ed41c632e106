"""Procedural textures of the synthetic person, per part, in each part's local frame.

The head carries hair and a face (eyes with irises, eyebrows, mouth; the nose is its own part), so its
orientation shows; the shirt has a pattern and a chest logo on the left side (left and right look different),
short sleeves; trousers (or shorts) with a belt, side seams and denim grain; skin on forearms and hands, a watch
on the left wrist; shoes with soles and laces.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from limbtorch.synthetic.scene import hash01
from limbtorch.synthetic.subject import PART_NAMES, Subject

__all__ = ["albedo"]

_PART = {n: i for i, n in enumerate(PART_NAMES)}
_GROUPS = {
    "head": ("head",), "skin": ("nose", "neck", "left_hand", "right_hand"), "torso": ("torso",),
    "pelvis": ("pelvis",), "upper_arm": ("left_upper_arm", "right_upper_arm"),
    "lower_arm": ("left_lower_arm", "right_lower_arm"), "thigh": ("left_thigh", "right_thigh"),
    "calf": ("left_calf", "right_calf"), "foot": ("left_foot", "right_foot"),
}


def _c(ref: Tensor, color: tuple[float, float, float]) -> Tensor:
    return ref.new_tensor(color)


def _ellipse(y: Tensor, z: Tensor, cy: float, cz: float, ry: float, rz: float) -> Tensor:
    return ((y - cy) / ry).square() + ((z - cz) / rz).square() < 1


def _head(q: Tensor, sub: Subject) -> Tensor:
    """(N, 3) albedo on the unit head sphere, q = (forward, left, up)."""
    x, y, z = q.unbind(-1)
    skin, hair = _c(q, sub.skin), _c(q, sub.hair)
    cheek = ((y.abs() - 0.45).square() + (z + 0.15).square() < 0.05) & (x > 0.5)
    col = torch.where(cheek[:, None], skin * q.new_tensor([1.02, 0.93, 0.93]), skin.expand(len(q), 3))
    ear = (y.abs() > 0.85) & (z.abs() < 0.22) & (x.abs() < 0.25)
    col = torch.where(ear[:, None], skin * 0.82, col)
    front = x > 0.45
    for side in (1.0, -1.0):
        white = front & _ellipse(y, z, 0.36 * side, 0.12, 0.15, 0.075)
        iris = front & _ellipse(y, z, 0.36 * side, 0.12, 0.065, 0.065)
        brow = front & _ellipse(y, z, 0.36 * side, 0.28, 0.17, 0.035)
        col = torch.where(white[:, None], _c(q, (0.92, 0.92, 0.90)), col)
        col = torch.where(iris[:, None], _c(q, sub.iris) * 0.6, col)
        col = torch.where(brow[:, None], hair * 0.8, col)
    mouth = front & _ellipse(y, z, 0.0, -0.47, 0.26, 0.06)
    col = torch.where(mouth[:, None], _c(q, sub.lips), col)
    back_low = -0.78 if sub.long_hair else -0.38
    is_hair = (z > 0.42 + 0.1 * x) | ((x < -0.12) & (z > back_low)) | ((x < 0.3) & (y.abs() > 0.6) & (z > 0.12))
    is_hair = is_hair & ~(ear & (z < 0.12))
    strands = 0.8 + 0.2 * hash01(torch.floor(torch.atan2(y, x) * 40), torch.floor(z * 12), salt=21).to(q)
    return torch.where(is_hair[:, None], hair * strands[:, None], col)


def _shirt(p: Tensor, sub: Subject, height: Tensor, around_m: Tensor) -> Tensor:
    """(N, 3) shirt colour with the subject's pattern; ``height``/``around_m`` are metres along/around the part."""
    a, b = _c(p, sub.shirt), _c(p, sub.shirt_alt)
    period = sub.stripe_m
    hz = torch.floor(height / period) % 2 == 1
    vt = torch.floor(around_m / period) % 2 == 1
    kind = sub.shirt_pattern
    alt = hz if kind == 1 else vt if kind == 2 else (hz ^ vt) if kind == 3 else torch.zeros_like(hz)
    weave = 0.95 + 0.05 * hash01(torch.floor(height / 0.006), torch.floor(around_m / 0.006), salt=22).to(p)
    col = torch.where(alt[:, None], b, a) * weave[:, None]
    if kind == 3:  # checks: a third, darker tone where both stripes meet
        col = torch.where((hz & vt)[:, None], a * 0.55, col)
    return col


def _trousers(p: Tensor, sub: Subject, height: Tensor, angle: Tensor) -> Tensor:
    grain = 0.88 + 0.12 * hash01(torch.floor(angle * 60), torch.floor(height / 0.004), salt=23).to(p)
    col = _c(p, sub.trousers) * grain[:, None]
    seam = torch.remainder(angle, math.pi).sub(math.pi / 2).abs() < 0.08  # lines down the sides (local +-y)
    return torch.where(seam[:, None], col * 0.7, col)


def albedo(part: Tensor, point: Tensor, length: Tensor, sub: Subject, scale: float) -> Tensor:
    """Surface colour of hit points, linear RGB in [0, 1].

    Args:
        part: (N,) int64 index into ``PART_NAMES``.
        point: (N, 3) hit points in the part's local frame before scaling.
        length: (N,) the part's length (local z of its distal sphere), metres.
        sub: the person.
        scale: body size relative to 1.75 m.

    Returns:
        (N, 3) colours.
    """
    out = _c(point, sub.skin).expand(len(point), 3).clone()
    lut = torch.zeros(len(PART_NAMES), dtype=torch.int64)
    for g, names in enumerate(_GROUPS.values()):
        lut[[_PART[n] for n in names]] = g
    group_of = lut.to(part.device).index_select(0, part)  # (N,)
    for g, group in enumerate(_GROUPS):  # a fixed list of materials
        idx = (group_of == g).nonzero()[:, 0]
        if idx.numel() == 0:
            continue
        p, L = point.index_select(0, idx), length.index_select(0, idx)
        skin = _c(p, sub.skin).expand(len(p), 3)
        x, y, z = p.unbind(-1)
        angle = torch.atan2(y, x)  # around the axis; 0 = local e1 (forward for the torso, backward for limbs)
        around = angle * 0.12 * scale
        if group == "head":
            col = _head(p, sub)
        elif group == "skin":
            col = skin * (0.96 + 0.04 * hash01(torch.floor(z / 0.01), torch.floor(angle * 8), salt=24)
                              .to(p))[:, None]
        elif group == "torso":
            col = _shirt(p, sub, z, around)
            left_chest = (x > 0) & (y > 0.03 * scale) & (y < 0.10 * scale) & (z > 0.62 * L) & (z < 0.74 * L)
            band = (x > 0) & (z > 0.5 * L) & (z < 0.58 * L) if sub.shirt_pattern == 4 else torch.zeros_like(x) > 1
            col = torch.where((left_chest | band)[:, None], _c(p, sub.shirt_alt) * 0.9, col)
            belt = (z > 0.045 * scale) & (z < 0.075 * scale)
            col = torch.where((z <= 0.045 * scale)[:, None], _trousers(p, sub, z, angle), col)
            col = torch.where(belt[:, None], _c(p, (0.10, 0.08, 0.06)), col)
        elif group == "pelvis":
            col = _trousers(p, sub, x, torch.atan2(z, y))
        elif group == "upper_arm":
            col = torch.where((z < sub.sleeve * L)[:, None], _shirt(p, sub, z, around), skin)
        elif group == "lower_arm":
            left = part[idx] == _PART["left_lower_arm"]
            watch = left & (z > L - 0.05 * scale) & (z < L - 0.02 * scale) if sub.watch else torch.zeros_like(left)
            col = torch.where(watch[:, None], _c(p, (0.12, 0.12, 0.14)), skin)
        elif group == "thigh":
            col = _trousers(p, sub, z, angle)
            if sub.shorts:
                col = torch.where((z > 0.55 * L)[:, None], skin, col)
        elif group == "calf":
            col = skin if sub.shorts else _trousers(p, sub, z, angle)
            if sub.shorts:
                col = torch.where((z > L - 0.07 * scale)[:, None], _c(p, (0.92, 0.92, 0.92)), col)
        else:  # feet: local e1 is up
            col = _c(p, sub.shoes).expand(len(p), 3)
            sole = x < -0.012 * scale
            laces = (x > 0.018 * scale) & (z > 0.3 * L) & (z < 0.8 * L) & (torch.floor(z / (0.015 * scale)) % 2 == 0)
            col = torch.where(sole[:, None], _c(p, sub.sole), col)
            col = torch.where(laces[:, None], _c(p, (0.9, 0.9, 0.9)), col)
        out.index_copy_(0, idx, col.to(out.dtype))
    return out
