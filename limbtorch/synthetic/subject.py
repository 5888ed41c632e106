"""The synthetic person: proportions and appearance drawn from a seed, and the body's parts as rounded cones.

Every part is a *rounded cone* (the convex hull of two spheres, i.e. a tapered cylinder with rounded ends) in
a local frame, mapped to the world by ``origin + rotation @ diag(scale) @ p``: a plain limb has scale 1, the
head is a unit sphere scaled to an ellipsoid, the torso is flattened front to back.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch import body

__all__ = ["PART_LIMBS", "PART_NAMES", "Parts", "Subject", "body_parts", "foot_spheres", "head_geometry", "place_head",
           "sample_subject"]

PART_NAMES: tuple[str, ...] = (
    "head", "nose", "neck", "torso", "pelvis",
    "left_upper_arm", "right_upper_arm", "left_lower_arm", "right_lower_arm", "left_hand", "right_hand",
    "left_thigh", "right_thigh", "left_calf", "right_calf", "left_foot", "right_foot",
)

PART_LIMBS: tuple[str | None, ...] = (
    "head", "head", "torso", "torso", "torso",
    "left_upper_arm", "right_upper_arm", "left_lower_arm", "right_lower_arm", "left_lower_arm", "right_lower_arm",
    "left_thigh", "right_thigh", "left_calf", "right_calf", "left_calf", "right_calf",
)
"""The ``limbtorch.body`` limb each part belongs to (hands count with the lower arms, feet with the calves)."""

Color = tuple[float, float, float]

_SKIN = ((0.95, 0.80, 0.69), (0.88, 0.69, 0.56), (0.77, 0.58, 0.44), (0.63, 0.45, 0.33), (0.46, 0.32, 0.23),
         (0.34, 0.23, 0.17))
_HAIR = ((0.05, 0.04, 0.04), (0.18, 0.11, 0.07), (0.36, 0.23, 0.13), (0.78, 0.64, 0.38), (0.55, 0.22, 0.10),
         (0.62, 0.62, 0.62))
_TROUSERS = ((0.16, 0.24, 0.42), (0.08, 0.08, 0.09), (0.62, 0.55, 0.40), (0.38, 0.38, 0.40), (0.20, 0.28, 0.18),
             (0.36, 0.24, 0.16), (0.28, 0.40, 0.62))
_SHOES = ((0.06, 0.06, 0.06), (0.92, 0.92, 0.90), (0.35, 0.20, 0.10), (0.45, 0.45, 0.48), (0.70, 0.12, 0.10))


@dataclass(frozen=True)
class Subject:
    """One person: body proportions and clothing.

    Lengths are relative factors on the nominal 1.75 m skeleton of ``limbtorch.body``; colours are linear RGB in
    [0, 1]. ``shirt_pattern``: 0 plain, 1 horizontal stripes, 2 vertical stripes, 3 checks, 4 chest band.
    """

    height_m: float = 1.75
    torso: float = 1.0
    upper_arm: float = 1.0
    lower_arm: float = 1.0
    thigh: float = 1.0
    calf: float = 1.0
    shoulder_width: float = 1.0
    hip_width: float = 1.0
    head: float = 1.0
    girth: float = 1.0
    skin: Color = _SKIN[1]
    hair: Color = _HAIR[1]
    shirt: Color = (0.70, 0.15, 0.15)
    shirt_alt: Color = (0.92, 0.92, 0.88)
    trousers: Color = _TROUSERS[0]
    shoes: Color = _SHOES[0]
    sole: Color = (0.90, 0.88, 0.82)
    lips: Color = (0.60, 0.25, 0.25)
    iris: Color = (0.20, 0.14, 0.08)
    shirt_pattern: int = 1
    stripe_m: float = 0.07
    sleeve: float = 0.5
    shorts: bool = False
    long_hair: bool = False
    watch: bool = True

    @property
    def scale(self) -> float:
        """Overall size relative to the nominal 1.75 m adult."""
        return self.height_m / 1.75


def _hsv(h: float, s: float, v: float) -> Color:
    k = [(n + h * 6) % 6 for n in (5, 3, 1)]
    return tuple(v - v * s * max(0.0, min(x, 4 - x, 1.0)) for x in k)  # type: ignore[return-value]


def _lerp(a: Color, b: Color, w: float) -> Color:
    return tuple(x + (y - x) * w for x, y in zip(a, b, strict=True))  # type: ignore[return-value]


def sample_subject(seed: int) -> Subject:
    """A person drawn from ``seed``: height and segment lengths within about +-10 %, girth, skin tone, hair,
    clothing colours and patterns (different seeds, different people; same seed, same person).
    """
    gen = torch.Generator().manual_seed(int(seed) * 7919 + 17)
    r = torch.rand(40, generator=gen, dtype=torch.float64).tolist()

    def u(i: int, lo: float, hi: float) -> float:
        return lo + (hi - lo) * r[i]

    def pick(i: int, options: tuple) -> object:
        return options[min(int(r[i] * len(options)), len(options) - 1)]

    skin_pos = r[10] * (len(_SKIN) - 1)
    lo = int(skin_pos)
    skin = _lerp(_SKIN[lo], _SKIN[min(lo + 1, len(_SKIN) - 1)], skin_pos - lo)
    shirt = _hsv(r[11], u(12, 0.35, 0.9), u(13, 0.35, 0.9))
    alt_kind = r[14]
    shirt_alt = ((0.93, 0.93, 0.90) if alt_kind < 0.35 else (0.08, 0.08, 0.10) if alt_kind < 0.55
                 else _hsv((r[11] + u(15, 0.25, 0.75)) % 1.0, u(16, 0.5, 0.9), u(17, 0.55, 0.95)))
    return Subject(
        height_m=1.75 * u(0, 0.90, 1.10), torso=u(1, 0.95, 1.05), upper_arm=u(2, 0.95, 1.05),
        lower_arm=u(3, 0.95, 1.05), thigh=u(4, 0.95, 1.05), calf=u(5, 0.95, 1.05),
        shoulder_width=u(6, 0.92, 1.08), hip_width=u(7, 0.92, 1.08), head=u(8, 0.94, 1.06), girth=u(9, 0.9, 1.12),
        skin=skin, hair=pick(18, _HAIR), shirt=shirt, shirt_alt=shirt_alt,  # type: ignore[arg-type]
        trousers=pick(19, _TROUSERS), shoes=pick(20, _SHOES),  # type: ignore[arg-type]
        sole=(0.90, 0.88, 0.82) if r[21] < 0.6 else (0.25, 0.20, 0.16),
        lips=_lerp(skin, (0.55, 0.15, 0.18), 0.55), iris=pick(22, ((0.20, 0.13, 0.07), (0.25, 0.40, 0.55),
                                                                 (0.30, 0.38, 0.22))),  # type: ignore[arg-type]
        shirt_pattern=int(r[23] * 5) % 5, stripe_m=u(24, 0.04, 0.10), sleeve=u(25, 0.3, 0.85),
        shorts=r[26] < 0.2, long_hair=r[27] < 0.35, watch=r[28] < 0.7,
    )


@dataclass(frozen=True)
class Parts:
    """P rounded-cone parts per frame (P = len(PART_NAMES)), world frame, metres.

    origin: (B, P, 3) centre of the local frame (the proximal sphere's centre).
    rotation: (B, P, 3, 3) local-to-world rotation, columns = local axes.
    scale: (B, P, 3) stretch of the local axes (ellipsoid semi-axes for the head).
    length: (B, P) distance between the two sphere centres along local z (before scaling).
    radius: (B, P, 2) sphere radii at local z = 0 and z = length (before scaling).
    """

    origin: Tensor
    rotation: Tensor
    scale: Tensor
    length: Tensor
    radius: Tensor


def head_geometry(subject: Subject, scale: float | None = None) -> tuple[float, float, float, float]:
    """Head ellipsoid semi-axes (forward, left, up) and its centre's drop below ``head_top``, metres.

    ``head_top`` and the nose lie 2 cm / 2 mm inside the surface, so their projections fall on the head.
    """
    s = (subject.scale if scale is None else scale) * subject.head
    a_fwd, a_lat, a_up = 0.100 * s, 0.079 * s, 0.118 * s
    return a_fwd, a_lat, a_up, a_up - 0.02 * s


def place_head(neck: Tensor, up: Tensor, forward: Tensor, subject: Subject, scale: float | None = None
               ) -> tuple[Tensor, Tensor]:
    """Head top and nose from the neck, the head's up direction and where the face looks.

    Args:
        neck: (*, 3) neck joints, metres.
        up: (*, 3) head axis direction (neck -> head top), need not be unit.
        forward: (*, 3) facing direction, need not be unit nor orthogonal to ``up``.
        subject: head size.
        scale: body size relative to 1.75 m (default: the subject's).

    Returns:
        head_top (*, 3) and nose (*, 3), metres: the nose is the centre of the nose sphere, which sits on the head
        ellipsoid's front below its centre.
    """
    s = subject.scale if scale is None else scale
    a_fwd, _, a_up, drop = head_geometry(subject, s)
    up = torch.nn.functional.normalize(up, dim=-1)
    fwd = torch.nn.functional.normalize(forward - (forward * up).sum(-1, keepdim=True) * up, dim=-1)
    head_top = neck + 0.265 * s * (0.5 + 0.5 * subject.head) * up
    centre = head_top - drop * up
    nose = centre + (a_fwd - 0.004 * s) * fwd - 0.025 * s * up
    return head_top, nose


def foot_spheres(ankle: Tensor, toe: Tensor, scale: float) -> tuple[Tensor, Tensor, float, float]:
    """Heel and toe sphere centres of a foot from its ankle and toe tip.

    Args:
        ankle: (*, 3) ankle joints, metres.
        toe: (*, 3) toe tips, metres.
        scale: body size relative to 1.75 m.

    Returns:
        heel centre (*, 3), toe centre (*, 3), heel radius, toe radius (metres).
    """
    seg = toe - ankle
    along = torch.nn.functional.normalize(seg, dim=-1)  # (*, 3)
    up = torch.zeros_like(along)
    up[..., 2] = 1.0
    up = torch.nn.functional.normalize(up - (up * along).sum(-1, keepdim=True) * along, dim=-1)
    r_heel, r_toe = 0.035 * scale, 0.025 * scale
    heel = ankle + scale * (-0.038 * along - 0.051 * up)
    tip = seg.norm(dim=-1, keepdim=True)
    toe_c = ankle + (tip - r_toe) * along - 0.0064 * scale * up
    return heel, toe_c, r_heel, r_toe


def _frame(axis: Tensor, ref: Tensor) -> Tensor:
    """(*, 3, 3) rotation with e3 = unit axis and e1 = ref made orthogonal to it."""
    e3 = torch.nn.functional.normalize(axis, dim=-1)
    e1 = torch.nn.functional.normalize(ref - (ref * e3).sum(-1, keepdim=True) * e3, dim=-1)
    return torch.stack([e1, torch.linalg.cross(e3, e1), e3], dim=-1)


def body_parts(joints: Tensor, toes: Tensor, subject: Subject, scale: float | None = None) -> Parts:
    """The person's parts as rounded cones.

    Args:
        joints: (B, J, 3) joints in ``limbtorch.body.JOINT_NAMES`` order, world frame, metres.
        toes: (B, 2, 3) left and right toe tips, metres.
        subject: radii, head size and the like.
        scale: body size relative to 1.75 m (default: the subject's; the BVH path passes the file's).

    Returns:
        ``Parts`` with P = len(PART_NAMES) parts in that order.
    """
    s = subject.scale if scale is None else scale
    g = s * subject.girth
    j = {n: joints[:, i] for i, n in enumerate(body.JOINT_NAMES)}  # name -> (B, 3)
    poses = body.limb_poses(joints)
    rot = {n: poses.rotation[:, i] for i, n in enumerate(poses.limbs)}  # name -> (B, 3, 3)
    one = joints.new_ones(joints.shape[0])  # (B,)
    tiny = 1e-4 * s
    a_fwd, a_lat, a_up, drop = head_geometry(subject, s)
    head_axis = rot["head"][..., 2]
    head_c = j["head_top"] - drop * head_axis  # (B, 3)
    parts: list[tuple[Tensor, Tensor, tuple[float, float, float], Tensor, float, float]] = [
        (head_c, rot["head"], (a_fwd, a_lat, a_up), tiny * one, 1.0, 1.0),
        (j["nose"], rot["head"], (1.0, 1.0, 1.0), tiny * one, 0.022 * s * subject.head, 0.022 * s * subject.head),
        (j["neck"], rot["head"], (1.0, 1.0, 1.0), (head_c - j["neck"]).norm(dim=-1), 0.056 * g, 0.05 * g),
    ]
    torso_len = (j["neck"] - j["pelvis"]).norm(dim=-1)
    torso_axis = rot["torso"][..., 2]
    width = subject.shoulder_width
    parts.append((j["pelvis"] + 0.07 * s * torso_axis, rot["torso"], (0.62, 1.0, 1.0),
                  (torso_len - 0.20 * s).clamp_min(0.1 * s), 0.140 * g * subject.hip_width, 0.165 * g * width))
    hips = j["left_hip"] - j["right_hip"]
    parts.append((j["right_hip"], _frame(hips, rot["torso"][..., 0]), (1.0, 0.85, 1.0), hips.norm(dim=-1),
                  0.095 * g, 0.095 * g))
    limb_parts = {"upper_arm": ("shoulder", "elbow"), "lower_arm": ("elbow", "wrist")}
    for part, (a, b) in limb_parts.items():
        for side in ("left", "right"):
            lb = body.limb(f"{side}_{part}")
            seg = j[f"{side}_{b}"] - j[f"{side}_{a}"]
            parts.append((j[f"{side}_{a}"], rot[lb.name], (1.0, 1.0, 1.0), seg.norm(dim=-1),
                          lb.radius_proximal_m * g, lb.radius_distal_m * g))
    for side in ("left", "right"):
        parts.append((j[f"{side}_wrist"], rot[f"{side}_lower_arm"], (1.0, 1.0, 1.0), 0.085 * s * one,
                      0.033 * g, 0.028 * g))
    for part, (a, b) in {"thigh": ("hip", "knee"), "calf": ("knee", "ankle")}.items():
        for side in ("left", "right"):
            lb = body.limb(f"{side}_{part}")
            seg = j[f"{side}_{b}"] - j[f"{side}_{a}"]
            parts.append((j[f"{side}_{a}"], rot[lb.name], (1.0, 1.0, 1.0), seg.norm(dim=-1),
                          lb.radius_proximal_m * g, lb.radius_distal_m * g))
    for k, side in enumerate(("left", "right")):
        heel, toe_c, r_heel, r_toe = foot_spheres(j[f"{side}_ankle"], toes[:, k], s)
        up = torch.zeros_like(heel)
        up[..., 2] = 1.0
        parts.append((heel, _frame(toe_c - heel, up), (1.0, 1.0, 1.0), (toe_c - heel).norm(dim=-1), r_heel, r_toe))
    return Parts(
        origin=torch.stack([p[0] for p in parts], 1),  # (B, P, 3)
        rotation=torch.stack([p[1] for p in parts], 1),  # (B, P, 3, 3)
        scale=joints.new_tensor([p[2] for p in parts]).expand(joints.shape[0], -1, -1),  # (B, P, 3)
        length=torch.stack([p[3] for p in parts], 1),  # (B, P)
        radius=joints.new_tensor([[p[4], p[5]] for p in parts]).expand(joints.shape[0], -1, -1),  # (B, P, 2)
    )
