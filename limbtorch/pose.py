"""Nearest-neighbour pose lookup: the training example whose eigen coefficients are closest gives the pose.

``PoseTable`` holds one limb's examples; ``PoseBank`` stacks the tables of L limbs (padded) so that
``lookup_poses`` answers every limb's queries in one batched distance computation.

Pose from any view: a single-view crop's nearest training crop (of any training camera) gives the limb's
orientation relative to that camera's line of sight (``ray_frames``: the frame whose z axis runs along the ray to
the limb); the same relative orientation seen along the test camera's ray, turned back to the world, is that view's
estimate, and ``fuse_rotations`` averages the views' estimates (chordal mean).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import check_shape
from limbtorch.proposals import Proposals

__all__ = ["PoseBank", "PoseTable", "composite_proposals", "fuse_rotations", "lookup_poses", "nearest_pose",
           "nearest_poses", "person_left", "pooled_axis", "ray_frames", "view_proposals", "view_rotations"]

_SHORTLIST = 8  # nearest-example lookups: rows shortlisted by the matmul distance, then compared exactly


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
    """Index of the nearest training example (Euclidean, in coefficient space; ``_nearest_rows``).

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
    nearest = _nearest_rows(query, table.coefficients[None])[0]  # (Q,)
    return torch.where(torch.isfinite(query[0]).all(-1), nearest, -1).reshape(lead)


def nearest_poses(coefficients: Tensor, table: PoseTable, k: int) -> Tensor:
    """Indices of the ``k`` nearest training examples (Euclidean, in coefficient space, by exact distances).

    Args:
        coefficients: (*, J) query coefficients.
        table: the limb's training examples, (M, J) coefficients.
        k: how many (at most M are returned), at least 1.

    Returns:
        (*, min(k, M)) int64; out[..., i] = m means example m is the query's (i + 1)-th nearest (equally near ones in
        any order, which may differ between devices); -1 throughout for a query that is not finite.
    """
    check_shape(coefficients, f"* {table.coefficients.shape[1]}", "coefficients")
    if not isinstance(k, int) or isinstance(k, bool):
        raise TypeError(f"k: expected a positive int, got {type(k).__name__}")
    if k < 1:
        raise ValueError(f"k: expected a positive int, got {k}")
    lead = coefficients.shape[:-1]
    query = coefficients.reshape(-1, coefficients.shape[-1]).to(table.coefficients.dtype)  # (Q, J)
    finite = torch.isfinite(query).all(-1)  # (Q,)
    distance = torch.cdist(torch.where(finite[:, None], query, 0.0), table.coefficients,
                           compute_mode="donot_use_mm_for_euclid_dist")  # (Q, M), from the differences
    near = distance.topk(min(k, table.coefficients.shape[0]), -1, largest=False).indices  # (Q, k)
    return torch.where(finite[:, None], near, -1).reshape(*lead, near.shape[-1])


def person_left(coefficients: Tensor, table: PoseTable, sight: Tensor, seen: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """The person's left as the views see one limb (the head): each view's estimate is the mean left axis (the
    rotations' second column) of the ``k`` training crops nearest its crop (``nearest_poses``), turned from that
    view's line of sight to the world; the views that see the limb pooled (``pooled_axis``).

    Args:
        coefficients: (V, B, J) each view's crop of the limb in B frames, as the single-view model's coefficients.
        table: the limb's single-view training crops (rotations in each crop's sight frame, ``ray_frames``).
        sight: (B, V, 3, 3) each view's sight frame at the limb (``ray_frames``).
        seen: (B, V) bool, the views whose image holds the limb (a view that does not see it has no estimate).
        k: neighbours per view.

    Returns:
        left: (B, 3) unit, world frame (arbitrary where agreement is 0); agreement: (B,) the views' mean resultant
        length, in [0, 1] (0 with fewer than 2 views).
    """
    v, b = coefficients.shape[:2]
    check_shape(sight, f"{b} {v} 3 3", "sight")
    check_shape(seen, f"{b} {v}", "seen")
    near = nearest_poses(coefficients, table, k)  # (V, B, k)
    left_in_sight = table.rotation[near.clamp(min=0), :, 1].mean(-2)  # (V, B, 3) in each view's sight frame
    left_axes = (sight @ left_in_sight.transpose(0, 1)[..., None].to(sight))[..., 0]  # (B, V, 3) world
    return pooled_axis(left_axes, seen & (near[..., 0] >= 0).T)


def _nearest_rows(query: Tensor, rows: Tensor, padding: Tensor | None = None) -> Tensor:
    """(L, Q) index of each query's nearest row (the first of equally near ones), by exact distances.

    The matmul form of the squared distance, ||r||^2 - 2 q.r, shortlists the ``_SHORTLIST`` nearest rows; their
    distances are then computed from the differences, which the matmul form would get wrong for close points
    (pytorch issue #42479), and the nearest of those is taken, the lowest index first on ties.

    Args:
        query: (L, Q, J) queries (a non-finite one gives an arbitrary index).
        rows: (L, M, J) rows.
        padding: (L, M) bool, rows never to pick; None for none.
    """
    n_limbs, n_rows = rows.shape[:2]
    norms = rows.square().sum(-1)  # (L, M)
    if padding is not None:
        norms = norms.masked_fill(padding, torch.inf)
    approx = torch.baddbmm(norms[:, None, :], query, rows.transpose(1, 2), alpha=-2)  # (L, Q, M)
    short = approx.topk(min(_SHORTLIST, n_rows), -1, largest=False).indices.sort(-1).values  # (L, Q, S)
    picked = rows[torch.arange(n_limbs, device=rows.device)[:, None, None], short]  # (L, Q, S, J)
    exact = (picked - query[:, :, None]).square().sum(-1)  # (L, Q, S)
    if padding is not None:  # shortlisted padding (a limb of fewer rows than the shortlist)
        exact = exact.masked_fill(padding.gather(1, short.flatten(1)).view_as(short), torch.inf)
    return short.gather(-1, exact.argmin(-1, keepdim=True))[..., 0]


@dataclass(frozen=True)
class PoseBank:
    """The pose tables of L limbs stacked, padded to the largest M and J (``PoseBank.stack``).

    coefficients: (L, M, J) zero columns past each limb's own J (its model's components), zero rows past its M.
    axis: (L, M, 3); rotation: (L, M, 3, 3); offset: (L, M, 3): as in ``PoseTable``, zero in the padding.
    frame: (L, M) int64 training frame of each example, -1 in the padding.
    count: (L,) int64 examples per limb; rows m >= count[l] are padding.
    """

    coefficients: Tensor
    axis: Tensor
    rotation: Tensor
    offset: Tensor
    frame: Tensor
    count: Tensor

    @classmethod
    def stack(cls, tables: list[PoseTable] | tuple[PoseTable, ...]) -> PoseBank:
        """Stack L pose tables (at least one)."""
        if not tables:
            raise ValueError("tables: expected at least one PoseTable, got none")
        m = max(t.coefficients.shape[0] for t in tables)
        j = max(t.coefficients.shape[1] for t in tables)

        def pad(x: Tensor, cols: int = 0, value: float = 0.0) -> Tensor:  # rows to M (and columns to J)
            widths = [0, 0] * (x.dim() - 1) + [0, m - x.shape[0]]
            if cols:
                widths[1] = cols - x.shape[-1]
            return torch.nn.functional.pad(x, widths, value=value)

        return cls(torch.stack([pad(t.coefficients, j) for t in tables]), torch.stack([pad(t.axis) for t in tables]),
                   torch.stack([pad(t.rotation) for t in tables]), torch.stack([pad(t.offset) for t in tables]),
                   torch.stack([pad(t.frame, value=-1) for t in tables]),
                   torch.tensor([t.coefficients.shape[0] for t in tables], device=tables[0].frame.device))


def lookup_poses(coefficients: Tensor, bank: PoseBank) -> Tensor:
    """Index of each query's nearest training example of its own limb (``nearest_pose`` for all limbs at once).

    Args:
        coefficients: (*, L, K, J) queries, limb l's under its own model (columns past its J zero, as
            ``EigenBank.coefficients`` gives them).
        bank: the L limbs' training examples.

    Returns:
        (*, L, K) int64; out[..., l, k] = m means query k of limb l is nearest to bank example (l, m); -1 for a
        query that is not finite.
    """
    n_limbs, _, j = bank.coefficients.shape
    check_shape(coefficients, f"* {n_limbs} K {j}", "coefficients")
    lead, k = coefficients.shape[:-3], coefficients.shape[-2]
    query = coefficients.to(bank.coefficients.dtype).movedim(-3, 0).reshape(n_limbs, -1, j)  # (L, Q, J)
    padding = torch.arange(bank.coefficients.shape[1], device=query.device) >= bank.count[:, None]  # (L, M)
    nearest = _nearest_rows(query, bank.coefficients, padding)  # (L, Q)
    nearest = torch.where(torch.isfinite(query).all(-1), nearest, -1)
    return nearest.reshape(n_limbs, *lead, k).movedim(0, -2)


def ray_frames(centers: Tensor, R: Tensor, points: Tensor) -> Tensor:
    """Each view's line-of-sight frame at world points: columns (x, y, z) in world coordinates, z along the ray from
    the camera centre to the point, x the camera's x axis made orthogonal to z, y = z x x (for a point on the
    optical axis, the camera's own axes).

    Args:
        centers: (V, 3) camera centres, world frame, metres.
        R: (V, 3, 3) world -> camera rotations.
        points: (*, 3) world points, metres.

    Returns:
        (*, V, 3, 3) rotations (frame -> world).
    """
    check_shape(centers, "V 3", "centers")
    ray = torch.nn.functional.normalize(points[..., None, :] - centers, dim=-1)  # (*, V, 3)
    cam_x = R[:, 0, :].to(ray)  # (V, 3): the camera's x axis in world coordinates
    x = torch.nn.functional.normalize(cam_x - (cam_x * ray).sum(-1, keepdim=True) * ray, dim=-1)
    return torch.stack([x, torch.linalg.cross(ray, x), ray], -1)


def fuse_rotations(rotations: Tensor, weights: Tensor) -> Tensor:
    """Weighted chordal mean of rotations: the rotation nearest (Frobenius) to ``sum_v w_v R_v``.

    Args:
        rotations: (*, V, 3, 3); entries of zero weight may hold anything finite.
        weights: (*, V) non-negative; where all are zero the result is the identity.

    Returns:
        (*, 3, 3) rotations (det +1).
    """
    total = (weights[..., None, None] * rotations).sum(-3)  # (*, 3, 3)
    u, _, vh = torch.linalg.svd(total)
    fix = torch.ones_like(total[..., 0])  # (*, 3)
    fix[..., -1] = torch.det(u @ vh).sign().where(torch.det(u @ vh) != 0, torch.ones_like(fix[..., -1]))
    out = u @ torch.diag_embed(fix) @ vh
    none = weights.sum(-1) <= 0
    return torch.where(none[..., None, None], torch.eye(3, dtype=out.dtype, device=out.device), out)


def pooled_axis(axes: Tensor, found: Tensor) -> tuple[Tensor, Tensor]:
    """The direction the views see together: the unit sum of their axes, and how well they agree: the sum's length
    over the number of views with an estimate (their mean resultant length; 0 with fewer than 2 such views).

    Args:
        axes: (B, V, 3) one vector per view of length at most 1 (a unit axis, or the mean of several: shorter
            where they disagree); rows where ``found`` is False may hold anything finite.
        found: (B, V) bool, which views have an estimate.

    Returns:
        axis: (B, 3) unit sum (arbitrary where agreement is 0).
        agreement: (B,) in [0, 1].
    """
    dims = check_shape(axes, "B V 3", "axes")
    check_shape(found, "B V", "found", dims)
    if found.dtype != torch.bool:
        raise TypeError(f"found: expected dtype torch.bool, got {found.dtype}")
    count = found.sum(-1)  # (B,)
    resultant = (axes * found[..., None]).sum(1)  # (B, 3)
    agreement = torch.where(count >= 2, resultant.norm(dim=-1) / count.clamp(min=1), 0.0)
    return torch.nn.functional.normalize(resultant, dim=-1), agreement


def composite_proposals(limbs: tuple[str, ...], points: Tensor, scores: Tensor, coefficients: Tensor,
                        bank: PoseBank) -> Proposals:
    """Proposals of scored points with the pose of each one's nearest composite training example (the paper's).

    Args:
        limbs: the L limb names.
        points: (B, L, K, 3) world frame, metres; scores: (B, L, K) log ratios (-inf: not a proposal).
        coefficients: (B, L, K, J) their multi-view crops under each limb's composite model
            (``EigenBank.coefficients``).
        bank: the composite pose tables.

    Returns:
        ``Proposals``: each position moved by its example's offset, its axis and rotation, the example's training
        frame; not valid (frame -1) where the score is -inf or the crops are not finite.
    """
    m = lookup_poses(coefficients, bank)  # (B, L, K); -1 for a crop that is not finite
    limb = torch.arange(len(limbs), device=m.device)[:, None]  # (L, 1) against (B, L, K)
    valid = torch.isfinite(scores) & (m >= 0)
    m = m.clamp(min=0)
    return Proposals(limbs, points + bank.offset[limb, m].to(points), bank.axis[limb, m].to(points),
                     bank.rotation[limb, m].to(points), scores, torch.where(valid, bank.frame[limb, m], -1), valid)


def view_rotations(coefficients: Tensor, bank: PoseBank, centers: Tensor, R: Tensor, points: Tensor
                   ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Each view's estimate of the limb's rotation at points from its own crop: the nearest single-view training
    crop (of any training camera) gives the rotation relative to the line of sight, seen along this view's ray and
    turned to the world.

    Args:
        coefficients: (V, *, L, K, J) each view's crop under each limb's single-view model.
        bank: the single-view pose tables (rotations in the training camera's line-of-sight frame).
        centers: (V, 3) camera centres; R: (V, 3, 3) world -> camera.
        points: (*, L, K, 3) world frame, metres.

    Returns:
        rotations (V, *, L, K, 3, 3) world; found (V, *, L, K), whether the view's crop was finite; distance (V, *,
        L, K) to the match in coefficient space (inf where not found); the training frame of each match (-1).
    """
    m = lookup_poses(coefficients, bank)  # (V, *, L, K)
    limb = torch.arange(bank.coefficients.shape[0], device=m.device)[:, None]  # (L, 1) against (..., L, K)
    found = m >= 0
    m = m.clamp(min=0)
    sight = ray_frames(centers, R, points).movedim(-3, 0)  # (V, *, L, K, 3, 3)
    world = sight @ bank.rotation[limb, m].to(sight)
    distance = (coefficients - bank.coefficients[limb, m].to(coefficients)).norm(dim=-1)
    return world, found, distance.masked_fill(~found, torch.inf), bank.frame[limb, m].masked_fill(~found, -1)


def view_proposals(limbs: tuple[str, ...], points: Tensor, scores: Tensor, coefficients: Tensor, bank: PoseBank,
                   centers: Tensor, R: Tensor) -> Proposals:
    """Proposals with the pose from any view (``view_rotations``): the views' rotations averaged (chordal mean over
    the views with a finite crop); the training frame is that of the view whose match is closest.

    Args:
        limbs: the L names; points (B, L, K, 3); scores (B, L, K); coefficients (V, B, L, K, J); bank, centers, R:
            as ``view_rotations``.
    """
    world, found, distance, frame = view_rotations(coefficients, bank, centers, R, points)
    rotation = fuse_rotations(world.movedim(0, -3), found.movedim(0, -1).to(world)).to(points)  # (B, L, K, 3, 3)
    frame = frame.gather(0, distance.argmin(0, keepdim=True))[0]  # (B, L, K)
    valid = torch.isfinite(scores) & found.any(0)
    return Proposals(limbs, points, rotation[..., 2].contiguous(), rotation, scores, torch.where(valid, frame, -1),
                     valid)
