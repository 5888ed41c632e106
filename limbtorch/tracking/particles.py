"""Particle sets of part states (centre, rotation), and the rotation helpers that draw and jitter them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch.tracking.body_model import BodyModel

__all__ = ["Particles", "perturb_rotations", "random_rotations", "rotations_from_axes", "uniform_particles"]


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


def uniform_particles(model: BodyModel, shape: Sequence[int], n: int, generator: torch.Generator | None) -> Particles:
    """(*shape, P, n) particles uniform over each part's box (centres) and over all rotations."""
    box = model.box  # (P, 2, 3)
    u = torch.rand(*shape, model.num_parts, n, 3, generator=generator, device=box.device, dtype=box.dtype)
    centre = box[:, None, 0] + u * (box[:, None, 1] - box[:, None, 0])  # (*, P, n, 3)
    return Particles(centre, random_rotations(centre.shape[:-1], generator, like=centre))
