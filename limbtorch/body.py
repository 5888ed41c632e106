"""The skeleton: joint names, limb definitions and limb poses from 3D joints.

Joints (``JOINT_NAMES``, fixed order) are points in the world frame, metres. A limb runs from a proximal to a
distal joint and is drawn as a tapered cylinder with the radii of a ~1.75 m adult (``Limb``). ``limb_poses``
turns joints into limb centres, axes and full rotations; the rotation's roll comes from the neighbouring joints.

Rotation convention (``LimbPoses.rotation``, columns ``(e1, e2, e3)``, right-handed, ``e1 x e2 = e3``):

- ``e3`` is the limb axis, proximal -> distal joint.
- ``e2`` points to the person's left: the girdle's left-minus-right joint vector (hips for the legs, shoulders
  for the arms, both for the torso) made orthogonal to ``e3``. For the head, ``e1`` comes first instead: the
  neck -> nose vector made orthogonal to ``e3`` (so ``e1`` is where the face looks), and ``e2 = e3 x e1``.
- ``e1 = e2 x e3``: forward for the head and the torso (axes pointing up), backward for limbs hanging down.

So a limb-local point ``(x, y, z)`` sits at ``centre + rotation @ (x, y, z)`` in the world.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import check_floating, check_positive, check_shape, check_tensor

__all__ = [
    "BONES",
    "JOINT_NAMES",
    "LIMBS",
    "LIMB_NAMES",
    "PAPER_LIMB_NAMES",
    "Limb",
    "LimbPoses",
    "elbow_pairs",
    "joint_index",
    "joint_pairs",
    "limb",
    "limb_endpoints",
    "limb_poses",
    "mirror_limb",
    "standing_joints",
    "twin_pairs",
]

JOINT_NAMES: tuple[str, ...] = (
    "head_top", "neck", "nose",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "pelvis", "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)

LIMB_NAMES: tuple[str, ...] = (
    "head", "left_upper_arm", "right_upper_arm", "left_lower_arm", "right_lower_arm", "left_calf", "right_calf",
    "left_thigh", "right_thigh", "torso",
)

PAPER_LIMB_NAMES: tuple[str, ...] = LIMB_NAMES[:7]
"""The seven limbs of Bhatia et al. (2004), in the paper's order."""

BONES: tuple[tuple[str, str], ...] = (
    ("neck", "head_top"), ("neck", "nose"), ("neck", "pelvis"),
    ("neck", "left_shoulder"), ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
    ("neck", "right_shoulder"), ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
    ("pelvis", "left_hip"), ("left_hip", "left_knee"), ("left_knee", "left_ankle"),
    ("pelvis", "right_hip"), ("right_hip", "right_knee"), ("right_knee", "right_ankle"),
)
"""Joint pairs to draw a stick figure with."""


@dataclass(frozen=True)
class Limb:
    """One limb: a tapered cylinder from the proximal to the distal joint (nominal ~1.75 m adult).

    Attributes:
        name: limb name (one of ``LIMB_NAMES``).
        proximal: joint name at the limb's start.
        distal: joint name at the limb's end; the axis runs proximal -> distal.
        radius_proximal_m: radius at the proximal end, metres.
        radius_distal_m: radius at the distal end, metres.
        length_m: nominal proximal-distal distance, metres.
        color: draw colour, RGB 0..255 (the paper's colours for its seven limbs).
        depth_ratio: front-back radius over left-right radius (< 1 for the flattened torso).
    """

    name: str
    proximal: str
    distal: str
    radius_proximal_m: float
    radius_distal_m: float
    length_m: float
    color: tuple[int, int, int]
    depth_ratio: float = 1.0


LIMBS: tuple[Limb, ...] = (
    Limb("head", "neck", "head_top", 0.075, 0.085, 0.27, (0, 0, 0)),
    Limb("left_upper_arm", "left_shoulder", "left_elbow", 0.050, 0.040, 0.30, (0, 255, 0)),
    Limb("right_upper_arm", "right_shoulder", "right_elbow", 0.050, 0.040, 0.30, (255, 255, 0)),
    Limb("left_lower_arm", "left_elbow", "left_wrist", 0.040, 0.030, 0.26, (255, 255, 255)),
    Limb("right_lower_arm", "right_elbow", "right_wrist", 0.040, 0.030, 0.26, (255, 150, 0)),
    Limb("left_calf", "left_knee", "left_ankle", 0.055, 0.038, 0.43, (0, 255, 255)),
    Limb("right_calf", "right_knee", "right_ankle", 0.055, 0.038, 0.43, (0, 0, 255)),
    Limb("left_thigh", "left_hip", "left_knee", 0.080, 0.055, 0.43, (255, 0, 255)),
    Limb("right_thigh", "right_hip", "right_knee", 0.080, 0.055, 0.43, (128, 0, 255)),
    Limb("torso", "pelvis", "neck", 0.150, 0.170, 0.55, (255, 0, 0), depth_ratio=0.62),
)

_BY_NAME = {lb.name: lb for lb in LIMBS}
_JOINT_INDEX = {name: i for i, name in enumerate(JOINT_NAMES)}

# Roll reference of each limb: ("lateral", left joints, right joints) or ("forward", joint) -- see module doc.
_ROLL_REF: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]] = {
    "head": ("forward", ("nose",), ()),
    "torso": ("lateral", ("left_shoulder", "left_hip"), ("right_shoulder", "right_hip")),
    **{f"{s}_{p}": ("lateral", ("left_shoulder",), ("right_shoulder",))
       for s in ("left", "right") for p in ("upper_arm", "lower_arm")},
    **{f"{s}_{p}": ("lateral", ("left_hip",), ("right_hip",)) for s in ("left", "right") for p in ("thigh", "calf")},
}


# Standing pose of the nominal 1.75 m adult facing +y (left = -x, up = +z), feet on z = 0; (x, y, z) metres.
_STANDING: dict[str, tuple[float, float, float]] = {
    "head_top": (0.0, 0.0, 1.75), "neck": (0.0, 0.0, 1.485), "nose": (0.0, 0.10, 1.625),
    "left_shoulder": (-0.185, 0.0, 1.435), "right_shoulder": (0.185, 0.0, 1.435),
    "left_elbow": (-0.20, 0.0, 1.135), "right_elbow": (0.20, 0.0, 1.135),
    "left_wrist": (-0.21, 0.02, 0.875), "right_wrist": (0.21, 0.02, 0.875),
    "pelvis": (0.0, 0.0, 0.935), "left_hip": (-0.085, 0.0, 0.935), "right_hip": (0.085, 0.0, 0.935),
    "left_knee": (-0.09, 0.0, 0.505), "right_knee": (0.09, 0.0, 0.505),
    "left_ankle": (-0.095, 0.0, 0.075), "right_ankle": (0.095, 0.0, 0.075),
}


def standing_joints(height_m: float = 1.75, *, dtype: torch.dtype = torch.float32,
                    device: torch.device | str | None = None) -> Tensor:
    """(J, 3) joints of a person standing at the origin facing +y (left = -x, z up, feet on z = 0), metres.

    Args:
        height_m: body height; the nominal 1.75 m skeleton is scaled uniformly to it.
        dtype: floating dtype of the result.
        device: device of the result (None: the default device).
    """
    check_positive(height_m, "height_m", "a positive finite height")
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise TypeError(f"dtype: expected a floating torch.dtype, got {dtype!r}")
    pts = torch.tensor([_STANDING[n] for n in JOINT_NAMES], dtype=torch.float64) * (height_m / 1.75)
    return pts.to(device=device, dtype=dtype)  # (J, 3)


def limb(name: str) -> Limb:
    """The ``Limb`` called ``name``; raises ValueError naming the known limbs for an unknown one."""
    if name not in _BY_NAME:
        raise ValueError(f"limb: unknown limb {name!r}; expected one of {LIMB_NAMES}")
    return _BY_NAME[name]


def mirror_limb(name: str) -> str:
    """The left/right counterpart of a limb name (itself for head, torso)."""
    if name.startswith("left_"):
        return "right_" + name[len("left_"):]
    if name.startswith("right_"):
        return "left_" + name[len("right_"):]
    return name


def twin_pairs(limbs: Sequence[str]) -> list[tuple[int, int]]:
    """(left, right) indices into ``limbs`` of each left limb whose right twin is there too."""
    return [(i, limbs.index(mirror_limb(name))) for i, name in enumerate(limbs)
            if name.startswith("left_") and mirror_limb(name) in limbs]


def elbow_pairs(limbs: Sequence[str], lengths: Sequence[float], bend_deg: float) -> list[tuple[int, int, float]]:
    """(upper arm, its lower arm, distance) indices into ``limbs`` for each side with both, and the distance of the two
    centres with the elbow bent ``bend_deg`` from straight: centres a/2 and b/2 from the elbow (a, b the limbs'
    ``lengths``, metres), sqrt(a^2 + b^2 + 2 a b cos(bend)) / 2 (the elbow rule's least distance,
    ``DetectorConfig.elbow_deg``)."""
    names = tuple(limbs)
    if len(lengths) != len(names):
        raise ValueError(f"lengths: expected one length per limb ({len(names)}), got {len(lengths)}")
    bend = math.radians(bend_deg)
    out = []
    for side in ("left_", "right_"):
        if f"{side}upper_arm" in names and f"{side}lower_arm" in names:
            up, low = names.index(f"{side}upper_arm"), names.index(f"{side}lower_arm")
            a, b = float(lengths[up]), float(lengths[low])
            out.append((up, low, 0.5 * math.sqrt(a * a + b * b + 2 * a * b * math.cos(bend))))
    return out


def joint_pairs(limbs: Sequence[str], lengths: Sequence[float]) -> list[tuple[int, int, float, float]]:
    """(parent, child, a / 2, b / 2) for each two of ``limbs`` that meet at a joint: the parent's distal joint is the
    child's proximal one (upper and lower arm at the elbow, thigh and calf at the knee, torso and head at the neck),
    indices into ``limbs``, with half of each one's length (``lengths``, metres): the distance from its centre to the
    joint along its axis (``DetectorConfig.joint_sigma_m``'s rule, ``scoring.joint_first``). In ``LIMBS`` no limb is
    in two pairs (no chain of three limbs: the torso's distal joint, the neck, is the head's proximal one, and no limb
    starts where the head ends); ``scoring.joint_first`` refuses pairs that share a limb."""
    names = tuple(limbs)
    if len(lengths) != len(names):
        raise ValueError(f"lengths: expected one length per limb ({len(names)}), got {len(lengths)}")
    for length in lengths:
        check_positive(length, "lengths", "positive limb lengths in metres")
    out = []
    for i, parent in enumerate(names):
        for j, child in enumerate(names):
            if limb(parent).distal == limb(child).proximal:
                out.append((i, j, 0.5 * float(lengths[i]), 0.5 * float(lengths[j])))
    return out


def joint_index(name: str, joint_names: Sequence[str] = JOINT_NAMES) -> int:
    """Index of joint ``name`` in ``joint_names``; raises ValueError for an unknown name."""
    names = tuple(joint_names)
    if name not in names:
        raise ValueError(f"joint: unknown joint {name!r}; expected one of {names}")
    return names.index(name)


@dataclass(frozen=True)
class LimbPoses:
    """Poses of L limbs over leading dims ``*`` (usually T frames), world frame.

    Attributes:
        limbs: L limb names, in order.
        centre: (*, L, 3) midpoint of the proximal and distal joints, metres.
        axis: (*, L, 3) unit vectors, proximal -> distal joint.
        rotation: (*, L, 3, 3) columns (e1, e2, e3): e3 = axis, e2 = the person's left (for the head e1 = towards
            the nose), see the module docstring.
        length: (*, L) proximal-distal distance, metres.

    Every entry is NaN where a joint the limb needs is NaN (missing).
    """

    limbs: tuple[str, ...]
    centre: Tensor
    axis: Tensor
    rotation: Tensor
    length: Tensor

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> LimbPoses:
        """A copy with every tensor moved/cast."""
        return LimbPoses(self.limbs, *(x.to(device=device, dtype=dtype)
                                       for x in (self.centre, self.axis, self.rotation, self.length)))


def _limbs(limbs: Sequence[str] | str) -> tuple[Limb, ...]:
    if isinstance(limbs, str):
        limbs = (limbs,)
    out = tuple(limb(n) for n in limbs)
    if not out:
        raise ValueError("limbs: expected at least one limb name, got none")
    return out


def _check_joints(joints: Tensor, joint_names: Sequence[str]) -> dict[str, int]:
    check_tensor(joints, "joints")
    dims = check_shape(joints, f"* {len(tuple(joint_names))} 3", "joints")
    check_floating(joints, "joints")
    missing = [n for n in JOINT_NAMES if n not in tuple(joint_names)]
    if missing:
        raise ValueError(f"joint_names: missing joints {missing}")
    return dims


def _gather(joints: Tensor, names: Sequence[str], joint_names: Sequence[str]) -> Tensor:
    idx = torch.tensor([joint_index(n, joint_names) for n in names], dtype=torch.int64, device=joints.device)
    return joints.index_select(-2, idx)  # (*, len(names), 3)


def limb_endpoints(joints: Tensor, limbs: Sequence[str] | str = LIMB_NAMES, *,
                   joint_names: Sequence[str] = JOINT_NAMES) -> Tensor:
    """Proximal and distal joint of each limb.

    Args:
        joints: (*, J, 3) joint positions in ``joint_names`` order, metres (NaN = missing).
        limbs: L limb names.
        joint_names: J names of the joints' columns (default ``JOINT_NAMES``).

    Returns:
        (*, L, 2, 3): ``[..., l, 0]`` proximal, ``[..., l, 1]`` distal joint.
    """
    _check_joints(joints, joint_names)
    defs = _limbs(limbs)
    prox = _gather(joints, [lb.proximal for lb in defs], joint_names)  # (*, L, 3)
    dist = _gather(joints, [lb.distal for lb in defs], joint_names)  # (*, L, 3)
    return torch.stack([prox, dist], dim=-2)  # (*, L, 2, 3)


def limb_poses(joints: Tensor, limbs: Sequence[str] | str = LIMB_NAMES, *,
               joint_names: Sequence[str] = JOINT_NAMES) -> LimbPoses:
    """Centre, axis and rotation of each limb from 3D joints.

    Args:
        joints: (*, J, 3) joint positions, world frame, metres; NaN marks a missing joint.
        limbs: L limb names (default: all ``LIMB_NAMES``).
        joint_names: J names of the joints' columns (default ``JOINT_NAMES``).

    Returns:
        ``LimbPoses`` with (*, L, ...) tensors of ``joints``' dtype and device (NaN for a limb with a missing
        joint or of zero length; its gradients are zero); see the module docstring for the rotation convention.
        Where the roll reference is parallel to the axis (an arm raised sideways), ``e2``
        falls back to the world up (or x) direction made orthogonal to the axis.
    """
    _check_joints(joints, joint_names)
    defs = _limbs(limbs)
    ends = limb_endpoints(joints, [lb.name for lb in defs], joint_names=joint_names)  # (*, L, 2, 3)
    prox, dist = ends.unbind(-2)  # (*, L, 3) each
    forward = torch.tensor([_ROLL_REF[lb.name][0] == "forward" for lb in defs], device=joints.device)  # (L,)
    ref = torch.stack([_roll_reference(joints, lb.name, joint_names) for lb in defs], dim=-2)  # (*, L, 3)
    # Missing joints and zero-length limbs give NaN poses. Their inputs are swapped for a harmless pose first, so
    # that autograd never meets their NaNs (a NaN in an unused branch still reaches the shared girdle joints).
    bad = ends.isnan().flatten(-2).any(-1) | ref.isnan().any(-1) | (prox == dist).all(-1)  # (*, L)
    unit = torch.eye(3, dtype=joints.dtype, device=joints.device)
    prox = torch.where(bad[..., None], 0.0, prox)
    dist = torch.where(bad[..., None], unit[2], dist)
    ref = torch.where(bad[..., None], unit[1], ref)
    seg = dist - prox  # (*, L, 3)
    length = seg.norm(dim=-1)  # (*, L)
    axis = seg / length.clamp_min(torch.finfo(seg.dtype).tiny)[..., None]  # (*, L, 3)
    ref = torch.where(forward[:, None], ref - prox, ref)  # forward refs are points; lateral refs are vectors
    first = _orthogonal_unit(ref, axis)  # (*, L, 3): e1 for the head, e2 for the others
    other = torch.linalg.cross(axis, first)  # head: e2 = e3 x e1; others: e3 x e2 = -e1
    e1 = torch.where(forward[:, None], first, -other)
    e2 = torch.where(forward[:, None], other, first)
    rotation = torch.stack([e1, e2, axis], dim=-1)  # (*, L, 3, 3)

    nan = torch.full_like(length, float("nan"))
    centre = torch.where(bad[..., None], nan[..., None], 0.5 * (prox + dist))
    return LimbPoses(
        limbs=tuple(lb.name for lb in defs),
        centre=centre,
        axis=torch.where(bad[..., None], nan[..., None], axis),
        rotation=torch.where(bad[..., None, None], nan[..., None, None], rotation),
        length=torch.where(bad, nan, length),
    )


def _roll_reference(joints: Tensor, name: str, joint_names: Sequence[str]) -> Tensor:
    """(*, 3): the nose point (head) or the summed left-minus-right girdle vectors (others)."""
    kind, left, right = _ROLL_REF[name]
    if kind == "forward":
        return _gather(joints, left, joint_names)[..., 0, :]
    return (_gather(joints, left, joint_names) - _gather(joints, right, joint_names)).sum(-2)


def _orthogonal_unit(ref: Tensor, axis: Tensor) -> Tensor:
    """Unit vector of ``ref`` minus its component along unit ``axis``, with fallbacks when they are parallel."""
    def project_out(v: Tensor) -> Tensor:
        return v - (v * axis).sum(-1, keepdim=True) * axis

    perp = project_out(ref)
    up = torch.zeros_like(axis)
    up[..., 2] = 1.0
    side = torch.zeros_like(axis)
    side[..., 0] = 1.0
    up_perp = project_out(up)
    fallback = torch.where(up_perp.norm(dim=-1, keepdim=True) > 1e-3, up_perp, project_out(side))
    scale = ref.norm(dim=-1, keepdim=True)
    perp = torch.where(perp.norm(dim=-1, keepdim=True) > 1e-3 * scale, perp, fallback)
    return torch.nn.functional.normalize(perp, dim=-1)
