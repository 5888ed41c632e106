"""A loose-limbed body model inferred by particle belief propagation, fed by limbtorch's evidence and proposals.

The body is a tree of parts (the torso is the root; head, upper arms, thighs hang from it; lower arms and calves
from those). Each part's state is a centre (the midpoint of its proximal and distal joints) and a rotation
(columns ``e1, e2, e3``, ``e3`` = axis, as in ``limbtorch.body``). Neighbours are tied by soft joints: the joint
seen from the parent (a point fixed in the parent's frame) and from the child (fixed in the child's frame) should
coincide, up to a Gaussian of ``joint_sigma_m`` (Sigal et al. 2004's loose-limbed model, learned from mocap).

Inference is particle belief propagation (Ihler & McAllester 2009) in the spirit of the non-parametric BP of
Sigal et al. (2003, 2004): every part holds S particles; one iteration computes exact sum-product messages on the
tree between the particle sets (importance-corrected by a kernel estimate of each set's proposal density), then
redraws every part's particles from a mixture of its belief (resampled and jittered, with a shrinking kernel) and
its neighbours' messages (a neighbour's particle, drawn by its cavity weight, and a joint angle seen in training
place the part at that neighbour's joint). Everything is batched over (*, P, S): leading dims are frames and
independent runs, P parts, S particles; loops run only over tree levels and iterations.

References:
    Sigal, Bhatia, Roth, Black, Isard. Tracking loose-limbed people. CVPR 2004.
    Sigal, Isard, Sigelman, Black. Attractive people: assembling loose-limbed models using non-parametric
    belief propagation. NIPS 2003.
    Ihler, McAllester. Particle belief propagation. AISTATS 2009.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import check_count, check_floating, check_non_negative, check_shape, check_tensor
from limbtorch.body import JOINT_NAMES, LIMB_NAMES, joint_index, limb, limb_poses
from limbtorch.cameras import CameraRig
from limbtorch.detector import Detector
from limbtorch.training import fit_limb_boxes

__all__ = [
    "BodyModel", "Particles", "fit_body_model", "random_rotations", "rotations_from_axes", "perturb_rotations",
    "silhouette_coverage", "score_limbs", "belief_propagation", "resample", "kernel_log_density",
    "uniform_particles", "run_particle_bp",
]



@dataclass(frozen=True)
class BodyModel:
    """A tree of P parts with soft joints, learned from 3D joints (``fit_body_model``).

    parts: P part names (``limbtorch.body.LIMB_NAMES``); parent: P parent indices, -1 for the root.
    length: (P,) proximal-distal distance, metres. box: (P, 2, 3) where each part's centre can be.
    anchor_parent: (P, 3) the joint tying part p to its parent, in the parent's frame (zeros for the root).
    anchor_child: (P, 3) the same joint in part p's own frame. joint_sigma_m: (P,) its tolerance (root: 1).
    relative: (P, M, 3, 3) M training rotations of each part in its parent's frame, ``R_parent^T R_part`` (the
        joint-angle prior that message draws sample from; identity for the root).
    """

    parts: tuple[str, ...]
    parent: tuple[int, ...]
    length: Tensor
    box: Tensor
    anchor_parent: Tensor
    anchor_child: Tensor
    joint_sigma_m: Tensor
    relative: Tensor

    @property
    def num_parts(self) -> int:
        """P."""
        return len(self.parts)

    @property
    def depth(self) -> tuple[int, ...]:
        """Depth of each part in the tree (root 0)."""
        def up(p: int) -> int:
            return 0 if self.parent[p] < 0 else 1 + up(self.parent[p])
        return tuple(up(p) for p in range(self.num_parts))

    def endpoints(self, centre: Tensor, rotation: Tensor) -> Tensor:
        """(*, P, S, 2, 3) proximal and distal joints of states centre (*, P, S, 3), rotation (*, P, S, 3, 3)."""
        half = self.length[:, None, None] * centre.new_tensor([-0.5, 0.5])[:, None]  # (P, 2, 1)
        return centre[..., None, :] + half[:, None] * rotation[..., None, :, 2]  # (*, P, S, 2, 3)

    def keypoints(self, centre: Tensor, rotation: Tensor) -> tuple[Tensor, Tensor]:
        """Points that pin a part's pose: its endpoints, then the joints of its children (the torso's shoulders
        and hips), padded: (*, P, S, K, 3), and (P, K) bool, True where a keypoint is real."""
        kids = [[c for c in range(self.num_parts) if self.parent[c] == p] for p in range(self.num_parts)]
        width = max(len(k) for k in kids)
        pad = [k + [0] * (width - len(k)) for k in kids]
        local = self.anchor_parent[torch.tensor(pad, device=centre.device)].to(centre)  # (P, C, 3)
        pts = centre[..., None, :] + torch.einsum("...psij,pcj->...psci", rotation, local)  # (*, P, S, C, 3)
        mask = torch.tensor([[True, True] + [i < len(k) for i in range(width)] for k in kids], device=centre.device)
        return torch.cat([self.endpoints(centre, rotation), pts], -2), mask

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> BodyModel:
        """A copy on ``device`` / in ``dtype``."""
        f = {k: getattr(self, k).to(device=device, dtype=dtype) for k in
             ("length", "box", "anchor_parent", "anchor_child", "joint_sigma_m", "relative")}
        return BodyModel(self.parts, self.parent, **f)


def fit_body_model(joints: Tensor, parts: Sequence[str] = LIMB_NAMES, *, root: str = "torso",
                   joint_names: Sequence[str] = JOINT_NAMES, joint_sigma_m: float = 0.04,
                   box_margin_m: float = 0.15, max_relative: int = 256) -> BodyModel:
    """Learn part lengths, boxes and joint anchors (medians over frames) from training joints.

    A part's parent is the part whose distal joint is its proximal joint (elbow -> upper arm, knee -> thigh,
    neck -> torso), else the root (shoulders, hips).

    Args:
        joints: (T, J, 3) training joints, metres (NaN = missing).
        parts: P part names, including ``root``.
        root: the root part.
        joint_names: J joint names of ``joints``' columns.
        joint_sigma_m: tolerance of every joint, added in quadrature to the spread seen in training.
        box_margin_m: growth of each part's box (span of its training centres).
        max_relative: M, training frames (evenly spread) kept for the joint-angle prior.
    """
    check_tensor(joints, "joints")
    check_shape(joints, f"T {len(tuple(joint_names))} 3", "joints")
    check_floating(joints, "joints")
    if joints.shape[0] == 0:
        raise ValueError("joints: expected at least one training frame, got T = 0")
    check_non_negative(joint_sigma_m, "joint_sigma_m", "a non-negative finite distance")
    check_non_negative(box_margin_m, "box_margin_m", "a non-negative finite distance")
    check_count(max_relative, "max_relative")
    parts = tuple(parts)
    if root not in parts:
        raise ValueError(f"root: expected one of parts {parts}, got {root!r}")
    poses = limb_poses(joints, parts, joint_names=joint_names)  # (T, P, ...)
    defs = [limb(n) for n in parts]
    distal = {d.distal: i for i, d in enumerate(defs)}
    parent = [-1 if n == root else distal.get(defs[i].proximal, parts.index(root)) for i, n in enumerate(parts)]
    n_parts = len(parts)
    a_par, a_child, sigma = joints.new_zeros(n_parts, 3), joints.new_zeros(n_parts, 3), joints.new_ones(n_parts)
    for p, q in enumerate(parent):  # a small fixed list of parts
        if q < 0:
            continue
        joint = joints[:, joint_index(defs[p].proximal, joint_names)]  # (T, 3)
        in_parent = torch.einsum("tji,tj->ti", poses.rotation[:, q], joint - poses.centre[:, q])  # (T, 3)
        in_child = torch.einsum("tji,tj->ti", poses.rotation[:, p], joint - poses.centre[:, p])
        a_par[p], a_child[p] = in_parent.nanmedian(0).values, in_child.nanmedian(0).values
        spread = ((in_parent - a_par[p]).square().sum(-1).nanmean() + (in_child - a_child[p]).square().sum(-1)
                  .nanmean()) / 3
        sigma[p] = (joint_sigma_m**2 + spread).sqrt()
    parents = torch.tensor(parent, device=joints.device)  # (P,)
    complete = poses.rotation.flatten(1).isfinite().all(-1).nonzero()[:, 0]  # frames with every part
    if complete.numel() == 0:
        raise ValueError("joints: no frame has every joint the parts need")
    keep = complete[torch.linspace(0, complete.numel() - 1, min(max_relative, complete.numel())).round().long()]
    rot = poses.rotation[keep]  # (M, P, 3, 3)
    relative = (rot[:, parents.clamp_min(0)].transpose(-1, -2) @ rot).transpose(0, 1)  # (P, M, 3, 3)
    relative = torch.where((parents < 0)[:, None, None, None], torch.eye(3).to(relative), relative)
    return BodyModel(parts, tuple(parent), poses.length.nanmedian(0).values,
                     fit_limb_boxes(poses.centre, box_margin_m), a_par, a_child, sigma, relative.contiguous())


@dataclass(frozen=True)
class Particles:
    """S weighted particles per part: centre (*, P, S, 3) metres, rotation (*, P, S, 3, 3) (e3 = axis)."""

    centre: Tensor
    rotation: Tensor


def random_rotations(shape: Sequence[int], generator: torch.Generator | None, *, like: Tensor) -> Tensor:
    """(*shape, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions), on ``like``'s device/dtype."""
    q = torch.randn(*shape, 4, generator=generator, device=like.device, dtype=like.dtype)
    w, x, y, z = torch.nn.functional.normalize(q, dim=-1).unbind(-1)
    rows = [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]
    return torch.stack(rows, -1).unflatten(-1, (3, 3))


def rotations_from_axes(axis: Tensor, reference: Tensor) -> Tensor:
    """(*, 3, 3) rotations with e3 = unit ``axis`` (*, 3) and e1 = ``reference`` (*, 3) made orthogonal to it."""
    e3 = torch.nn.functional.normalize(axis, dim=-1)
    e1 = reference - (reference * e3).sum(-1, keepdim=True) * e3
    other = torch.zeros_like(e3)
    other[..., 0] = 1.0
    other = torch.where(e3[..., :1].abs() > 0.9, torch.roll(other, 1, -1), other)
    fallback = other - (other * e3).sum(-1, keepdim=True) * e3
    e1 = torch.nn.functional.normalize(torch.where(e1.norm(dim=-1, keepdim=True) > 1e-6, e1, fallback), dim=-1)
    return torch.stack([e1, torch.linalg.cross(e3, e1), e3], -1)


def perturb_rotations(rotation: Tensor, sigma_rad: Tensor | float, generator: torch.Generator | None) -> Tensor:
    """``rotation @ exp([w]x)`` with w ~ N(0, sigma^2 I) in the body frame (sigma broadcast over leading dims)."""
    w = torch.randn(rotation.shape[:-1], generator=generator, device=rotation.device, dtype=rotation.dtype)
    x, y, z = (w * torch.as_tensor(sigma_rad).to(w)[..., None]).unbind(-1)  # (*,) each
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).unflatten(-1, (3, 3))  # (*, 3, 3) [w]x
    return rotation @ torch.linalg.matrix_exp(skew)


def silhouette_coverage(masks: Tensor, rig: CameraRig, segments: Tensor, *, samples: int = 8) -> Tensor:
    """Share of points along each segment that project onto the foreground, over all views.

    Args:
        masks: (B, V, H, W) bool silhouettes (e.g. ``detector.background.foreground(frames)``).
        rig: the V cameras.
        segments: (B, N, 2, 3) [proximal, distal] endpoints, world frame, metres.
        samples: evenly spaced points per segment (both ends included).

    Returns:
        (B, N) in [0, 1]; a point outside a view's image counts as background in that view.
    """
    dims: dict[str, int] = {"V": rig.num_views}
    h, w = rig.max_image_size
    check_shape(masks, f"B V {h} {w}", "masks", dims)  # another size would look pixels up in the wrong places
    check_shape(segments, "B N 2 3", "segments", dims)
    if masks.dtype != torch.bool:
        raise TypeError(f"masks: expected dtype torch.bool, got {masks.dtype}")
    t = torch.linspace(0, 1, samples, device=segments.device, dtype=segments.dtype)[:, None]  # (samples, 1)
    pts = segments[..., :1, :] + t * (segments[..., 1:, :] - segments[..., :1, :])  # (B, N, samples, 3)
    b, n = segments.shape[:2]
    pix, _, valid = rig.project(pts.reshape(b, n * samples, 3).to(rig.dtype))  # (B, V, N*samples, 2)
    h, w = masks.shape[-2:]
    u = pix[..., 0].round().long().clamp(0, w - 1)
    v = pix[..., 1].round().long().clamp(0, h - 1)
    fg = torch.gather(masks.flatten(-2), 2, v * w + u) & valid  # (B, V, N*samples)
    return fg.to(segments.dtype).reshape(b, rig.num_views, n, samples).mean((1, 3))  # (B, N)


def score_limbs(detector: Detector, frames: Tensor, positions: Tensor) -> Tensor:
    """Every limb's log likelihood ratio at its own 3D positions (``Detector.score_limbs``), with a large negative
    finite value (-1e6) instead of -inf where a position falls outside some view, so that messages stay finite.

    Args:
        detector: a fitted ``limbtorch.Detector``.
        frames: (B, V, 3, H, W) uint8 frames (or float images in [0, 1]).
        positions: (B, L, N, 3) limb centres, world frame, metres, L = len(detector.limbs).

    Returns:
        (B, L, N) log ratio, in the dtype of ``positions``.
    """
    ratio = detector.score_limbs(frames, positions)
    return torch.where(torch.isfinite(ratio), ratio, ratio.new_tensor(-1e6)).to(positions.dtype)


def kernel_log_density(model: BodyModel, particles: Particles, bandwidth_m: Tensor | float) -> Tensor:
    """(*, P, S) log kernel density estimate of each part's particle set at its own particles (up to a constant).

    The kernel is a Gaussian of the mean squared distance between the parts' keypoints (endpoints and child
    joints), so it measures position and orientation in metres and ignores a limb's roll, which nothing sees.

    Args:
        model: the body model.
        particles: (*, P, S) particles.
        bandwidth_m: kernel width, metres: a float or (P,) one per part.
    """
    kp, mask = model.keypoints(particles.centre, particles.rotation)  # (*, P, S, K, 3), (P, K)
    share = mask.to(kp.dtype) / mask.sum(-1, keepdim=True)  # (P, K): each real keypoint's weight
    flat = (kp * share[:, None, :, None].sqrt()).flatten(-2)  # (*, P, S, 3K)
    d2 = torch.cdist(flat, flat).square()  # (*, P, S, S) mean squared keypoint distance
    h = torch.as_tensor(bandwidth_m, device=flat.device, dtype=flat.dtype).reshape(-1, 1, 1)  # (P or 1, 1, 1)
    if not bool(((h > 0) & (h < math.inf)).all()):
        raise ValueError(f"bandwidth_m: expected positive finite widths, got {bandwidth_m!r}")
    return torch.logsumexp(-d2 / (2 * h.square()), -1) - math.log(d2.shape[-1])


def _joint_positions(model: BodyModel, particles: Particles) -> tuple[Tensor, Tensor]:
    """Each part's joint to its parent as the parent places it and as the part places it: two (*, P, S, 3)."""
    parent = torch.tensor(model.parent, device=particles.centre.device).clamp_min(0)  # the root's row is unused
    c, r = particles.centre, particles.rotation
    from_parent = c[..., parent, :, :] + torch.einsum("...psij,pj->...psi", r[..., parent, :, :, :],
                                                      model.anchor_parent)
    from_child = c + torch.einsum("...psij,pj->...psi", r, model.anchor_child)
    return from_parent, from_child


_LOG_FLOOR = -1e30  # log evidence below this counts as this (finite in float32)


def belief_propagation(model: BodyModel, particles: Particles, log_evidence: Tensor, log_proposal: Tensor
                       ) -> tuple[Tensor, Tensor]:
    """Sum-product messages on the body tree between particle sets (one upward and one downward sweep).

    The message of part j to its neighbour i at particle x_i^s is
    ``log sum_t psi(x_i^s, x_j^t) phi_j(x_j^t) / q_j(x_j^t) prod_{k != i} m_kj(x_j^t)`` (normalised over s).

    Args:
        model: the body model (P parts).
        particles: (*, P, S) particles.
        log_evidence: (*, P, S) log local evidence phi of every particle.
        log_proposal: (*, P, S) log density q each particle was drawn from (up to a constant per part).

    Returns:
        log_weights (*, P, S): log belief / q, normalised over S (the importance weights of the marginals);
        cavity (*, 2, P, S): normalised log weights of the particles that send messages along each part's joint:
        ``[..., 0, c, :]`` over the parent's particles (message parent -> c), ``[..., 1, c, :]`` over c's (c ->
        parent).
    """
    n_parts = model.num_parts
    depth = model.depth
    parent = torch.tensor(model.parent, device=log_evidence.device)  # (P,)
    joint_p, joint_c = _joint_positions(model, particles)  # (*, P, S, 3)
    var = model.joint_sigma_m.to(joint_p.dtype).square()[:, None, None]  # (P, 1, 1)
    psi = -torch.cdist(joint_p, joint_c).square() / (2 * var)  # (*, P, S_parent, S_child)
    # A part whose every particle has -inf evidence (outside some view) would turn every message NaN: floored, its
    # particles weigh the same.
    base = log_evidence.clamp_min(_LOG_FLOOR) - log_proposal  # (*, P, S)
    up = torch.zeros_like(base)  # up[..., c, :]: message c -> parent(c), at the parent's particles
    down = torch.zeros_like(base)  # down[..., c, :]: message parent(c) -> c, at c's particles
    kids = parent.clamp_min(0)

    def from_children(msgs: Tensor) -> Tensor:
        mask = (parent >= 0).to(msgs.dtype)[:, None]  # the root sends nothing up
        return torch.zeros_like(msgs).index_add(-2, kids, msgs * mask)  # (*, P, S)

    for d in range(max(depth), 0, -1):  # upward sweep, one tree level at a time (a small fixed list)
        level = torch.tensor([p for p in range(n_parts) if depth[p] == d], device=base.device)  # parts at depth d
        inbound = (base + from_children(up)).index_select(-2, level)  # (*, n, S_child)
        msg = torch.logsumexp(psi.index_select(-3, level) + inbound[..., None, :], -1)  # (*, n, S_parent)
        up = up.index_copy(-2, level, msg - torch.logsumexp(msg, -1, keepdim=True))
    for d in range(1, max(depth) + 1):  # downward sweep
        level = torch.tensor([p for p in range(n_parts) if depth[p] == d], device=base.device)
        full = base + from_children(up) + down  # (*, P, S) the parents' full beliefs (their own downs are done)
        cav = full.index_select(-2, kids[level]) - up.index_select(-2, level)  # (*, n, S_parent)
        msg = torch.logsumexp(psi.index_select(-3, level) + cav[..., :, None], -2)  # (*, n, S_child)
        down = down.index_copy(-2, level, msg - torch.logsumexp(msg, -1, keepdim=True))
    belief = base + from_children(up) + down  # (*, P, S)
    cav_down = belief.index_select(-2, kids) - up  # over the parent's particles, without c's message
    cav_up = belief - down  # over c's particles, without the parent's message
    cavity = torch.stack([cav_down, cav_up], -3).log_softmax(-1)  # (*, 2, P, S)
    return belief.log_softmax(-1), cavity


def _categorical(logits: Tensor, n: int, generator: torch.Generator | None) -> Tensor:
    """(*, n) draws from softmax(logits (*, S)) by the Gumbel-max trick."""
    u = torch.rand(*logits.shape[:-1], n, logits.shape[-1], generator=generator, device=logits.device,
                   dtype=logits.dtype)
    gumbel = -torch.log(-torch.log(u.clamp(1e-12, 1 - 1e-7)))
    return (logits[..., None, :] + gumbel).argmax(-1)


def resample(model: BodyModel, particles: Particles, log_weights: Tensor, cavity: Tensor,
             generator: torch.Generator | None, *, position_sigma_m: float, rotation_sigma_rad: float,
             message_share: float = 0.5) -> Particles:
    """New particles for every part: from its belief (resampled, jittered) and from its neighbours' messages.

    A message draw picks one of the part's neighbours uniformly, a particle of it by its cavity weight and a
    training joint angle (``model.relative``); it puts the part at that angle to the neighbour's particle with
    its joint at the neighbour's joint, plus ``joint_sigma_m`` noise (and the rotation jitter).

    Args:
        model: the body model.
        particles: (*, P, S) current particles; log_weights (*, P, S) and cavity (*, 2, P, S) from
            ``belief_propagation``.
        generator: source of randomness.
        position_sigma_m: std of the centres' Gaussian jitter, metres.
        rotation_sigma_rad: std of the rotations' jitter (tangent-space Gaussian), radians.
        message_share: share of the S new particles drawn from messages (the last ones).

    Returns:
        (*, P, S) particles.
    """
    s, n_parts = log_weights.shape[-1], model.num_parts
    n_msg = int(round(message_share * s))
    pick = _categorical(log_weights, s - n_msg, generator)  # (*, P, S - n)
    centre = torch.gather(particles.centre, -2, pick[..., None].expand(*pick.shape, 3))
    rotation = torch.gather(particles.rotation, -3, pick[..., None, None].expand(*pick.shape, 3, 3))
    centre = centre + position_sigma_m * torch.randn(centre.shape, generator=generator, device=centre.device,
                                                     dtype=centre.dtype)
    if n_msg > 0:
        src, row, deg = _neighbour_table(model, centre.device)  # (P, D), (P, D), (P,)
        u = torch.rand(*pick.shape[:-1], n_msg, generator=generator, device=centre.device)
        slot = (u * deg[:, None]).long().clamp_max(src.shape[1] - 1)  # (*, P, n)
        flat = torch.arange(n_parts, device=centre.device)[:, None] * src.shape[1] + slot  # (*, P, n)
        rows = row.flatten()[flat]  # (*, P, n) cavity row: c (parent -> c) or P + c (c -> parent)
        logits = torch.gather(cavity.flatten(-3, -2)[..., None, :, :].expand(*rows.shape[:-1], -1, -1), -2,
                              rows[..., None].expand(*rows.shape, s))  # (*, P, n, S)
        t = _categorical(logits, 1, generator)[..., 0]  # (*, P, n) the sending particle
        source, edge, down = src.flatten()[flat], rows % n_parts, (rows < n_parts)[..., None]
        c_src, r_src = _pick(particles.centre, source, t), _pick(particles.rotation, source, t)  # (*, P, n, 3(, 3))
        a_src = torch.where(down, model.anchor_parent[edge], model.anchor_child[edge])  # (*, P, n, 3)
        a_dst = torch.where(down, model.anchor_child[edge], model.anchor_parent[edge])
        m = torch.randint(model.relative.shape[1], edge.shape, generator=generator, device=edge.device)
        rel = model.relative[edge, m]  # (*, P, n, 3, 3)
        r_new = r_src @ torch.where(down[..., None], rel, rel.transpose(-1, -2))
        joint = c_src + torch.einsum("...ij,...j->...i", r_src, a_src)
        noise = torch.randn(joint.shape, generator=generator, device=joint.device, dtype=joint.dtype)
        c_new = joint - torch.einsum("...ij,...j->...i", r_new, a_dst) + model.joint_sigma_m[edge][..., None] * noise
        centre, rotation = torch.cat([centre, c_new], -2), torch.cat([rotation, r_new], -3)
    return Particles(centre, perturb_rotations(rotation, rotation_sigma_rad, generator))


def _pick(x: Tensor, part: Tensor, index: Tensor) -> Tensor:
    """x (*, P, S, *e) at (part, index) given as (*, P, n) each -> (*, P, n, *e)."""
    lead = part.dim() - 2
    p, s = x.shape[lead], x.shape[lead + 1]
    tail = x.shape[lead + 2:]
    flat = x.reshape(*x.shape[:lead], p * s, *tail)  # (*, P*S, *e)
    rows = (part * s + index).flatten(-2)  # (*, P*n)
    idx = rows.reshape(*rows.shape, *([1] * len(tail))).expand(*rows.shape, *tail)
    return torch.gather(flat, lead, idx).reshape(*part.shape, *tail)


def _neighbour_table(model: BodyModel, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """Each part's neighbours, padded to D: the neighbour (P, D), the cavity row of the message it sends (P, D):
    c for parent -> c, P + c for c -> parent; and the number of neighbours (P,)."""
    n_parts, parent = model.num_parts, model.parent
    entries: list[list[tuple[int, int]]] = [[] for _ in range(n_parts)]
    for c, p in enumerate(parent):  # a small fixed list of joints
        if p >= 0:
            entries[c].append((p, c))
            entries[p].append((c, n_parts + c))
    width = max(len(e) for e in entries)
    pad = [e + [e[0]] * (width - len(e)) for e in entries]
    src = torch.tensor([[x[0] for x in e] for e in pad], device=device)
    row = torch.tensor([[x[1] for x in e] for e in pad], device=device)
    return src, row, torch.tensor([len(e) for e in entries], device=device)


def uniform_particles(model: BodyModel, shape: Sequence[int], n: int, generator: torch.Generator | None) -> Particles:
    """(*shape, P, n) particles uniform over each part's box (centres) and over all rotations."""
    box = model.box  # (P, 2, 3)
    u = torch.rand(*shape, model.num_parts, n, 3, generator=generator, device=box.device, dtype=box.dtype)
    centre = box[:, None, 0] + u * (box[:, None, 1] - box[:, None, 0])  # (*, P, n, 3)
    return Particles(centre, random_rotations(centre.shape[:-1], generator, like=centre))


def run_particle_bp(model: BodyModel, particles: Particles, evidence: Callable[[Particles], Tensor], *,
                    iterations: int, generator: torch.Generator | None, message_share: float = 0.5,
                    position_sigma_m: tuple[float, float] = (0.10, 0.01),
                    rotation_sigma_rad: tuple[float, float] = (0.4, 0.04), decay: float = 0.9,
                    init_bandwidth_m: float = 0.05) -> tuple[Particles, Tensor, Tensor]:
    """Iterate ``belief_propagation`` and ``resample``; the jitter shrinks by ``decay`` per iteration.

    Args:
        model: the body model (P parts).
        particles: (*, P, S) initial particles.
        evidence: maps (*, P, S) particles to their (*, P, S) log local evidence.
        iterations: I message-passing iterations (the first one runs on the initial particles).
        generator: source of randomness.
        message_share: share of each part's particles redrawn from its neighbours' messages.
        position_sigma_m: (first, floor) std of the centre jitter, metres.
        rotation_sigma_rad: (first, floor) std of the rotation jitter, radians.
        decay: factor of both jitters per iteration.
        init_bandwidth_m: kernel width of the proposal-density estimate of the initial particles.

    Returns:
        The last particles (*, P, S), their log weights (*, P, S), and the belief-mean endpoints of every
        iteration (I, *, P, 2, 3) (``model.endpoints`` of the particles, weighted).
    """
    check_count(iterations, "iterations")
    if particles.centre.shape[-2] == 0:
        raise ValueError("particles: expected at least one particle per part, got S = 0")
    history = []
    log_w = particles.centre.new_zeros(particles.centre.shape[:-1])
    bandwidth: Tensor | float = init_bandwidth_m
    for it in range(iterations):  # message-passing iterations
        log_q = kernel_log_density(model, particles, bandwidth)  # (*, P, S)
        log_w, cavity = belief_propagation(model, particles, evidence(particles), log_q)
        ends = model.endpoints(particles.centre, particles.rotation)  # (*, P, S, 2, 3)
        history.append((log_w.exp()[..., None, None] * ends).sum(-3))  # (*, P, 2, 3)
        if it + 1 < iterations:
            sig_c = max(position_sigma_m[1], position_sigma_m[0] * decay**it)
            sig_r = max(rotation_sigma_rad[1], rotation_sigma_rad[0] * decay**it)
            particles = resample(model, particles, log_w, cavity, generator, position_sigma_m=sig_c,
                                 rotation_sigma_rad=sig_r, message_share=message_share)
            bandwidth = (sig_c**2 + (2 / 3) * (model.length / 2 * sig_r).square()).sqrt()  # (P,) keypoint jitter
    return particles, log_w, torch.stack(history)
