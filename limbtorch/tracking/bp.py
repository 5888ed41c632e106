"""Particle belief propagation on the body tree: messages, beliefs, resampling, the iteration loop.

References:
    Ihler, McAllester. Particle belief propagation. AISTATS 2009.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from limbtorch._check import check_count
from limbtorch.tracking.body_model import BodyModel
from limbtorch.tracking.particles import Particles, perturb_rotations

__all__ = ["belief_propagation", "kernel_log_density", "resample", "run_particle_bp"]

_LOG_FLOOR = -1e30  # log evidence below this counts as this (finite in float32)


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
