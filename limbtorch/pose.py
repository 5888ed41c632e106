"""Nearest-neighbour pose lookup: the training example whose eigen coefficients are closest gives the pose."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import check_shape

__all__ = ["PoseTable", "nearest_pose"]


@dataclass(frozen=True)
class PoseTable:
    """One limb's training examples.

    coefficients: (M, J) eigen coefficients y of each training crop (J = the limb model's components).
    axis: (M, 3) unit limb axis, proximal -> distal joint, world frame.
    rotation: (M, 3, 3) limb rotation (columns: x, y, axis), world frame.
    offset: (M, 3) limb centre minus the point the crop was taken at, metres (zero for crops at the centre).
    frame: (M,) int64; frame[m] = t means example m came from training frame t.
    """

    coefficients: Tensor
    axis: Tensor
    rotation: Tensor
    offset: Tensor
    frame: Tensor

    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        check_shape(self.coefficients, "M J", "coefficients", dims)
        check_shape(self.axis, "M 3", "axis", dims)
        check_shape(self.rotation, "M 3 3", "rotation", dims)
        check_shape(self.offset, "M 3", "offset", dims)
        check_shape(self.frame, "M", "frame", dims)
        if dims["M"] < 1:
            raise ValueError("coefficients: expected at least one training example, got M=0")
        for name in ("coefficients", "axis", "rotation", "offset"):
            if not bool(torch.isfinite(getattr(self, name)).all()):  # a NaN row would be everyone's nearest
                raise ValueError(f"{name}: expected finite values in every training example")
        if self.frame.dtype != torch.int64:
            raise TypeError(f"frame: expected int64 training frame indices, got {self.frame.dtype}")

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> PoseTable:
        """A copy on ``device``, floating tensors in ``dtype``."""
        return PoseTable(*(t.to(device=device, dtype=dtype) for t in (self.coefficients, self.axis, self.rotation,
                                                                        self.offset)), self.frame.to(device))

    def state_dict(self) -> dict[str, Tensor]:
        """Flat dict of tensors."""
        return {"coefficients": self.coefficients, "axis": self.axis, "rotation": self.rotation,
                "offset": self.offset, "frame": self.frame}

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor]) -> PoseTable:
        """Inverse of ``state_dict``."""
        missing = {"coefficients", "axis", "rotation", "offset", "frame"} - set(state)
        if missing:
            raise ValueError(f"state: missing pose table keys {sorted(missing)}")
        return cls(state["coefficients"], state["axis"], state["rotation"], state["offset"], state["frame"])


def nearest_pose(coefficients: Tensor, table: PoseTable) -> Tensor:
    """Index of the nearest training example (Euclidean, in coefficient space).

    Exact distances (``compute_mode="donot_use_mm_for_euclid_dist"``): the matmul form of ``torch.cdist`` loses
    precision for close points (pytorch issue #42479).

    Args:
        coefficients: (*, J) query coefficients.
        table: the limb's training examples, (M, J) coefficients.

    Returns:
        (*,) int64; out[...] = m means the query's nearest training example is m; -1 for a query that is not
        finite.
    """
    check_shape(coefficients, f"* {table.coefficients.shape[1]}", "coefficients")
    lead = coefficients.shape[:-1]
    query = coefficients.reshape(1, -1, coefficients.shape[-1]).to(table.coefficients.dtype)  # (1, Q, J)
    dist = torch.cdist(query, table.coefficients[None], compute_mode="donot_use_mm_for_euclid_dist")  # (1, Q, M)
    nearest = dist[0].argmin(-1)  # (Q,)
    return torch.where(torch.isfinite(query[0]).all(-1), nearest, -1).reshape(lead)
