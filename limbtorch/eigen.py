"""Multi-view eigen models (PCA) and their Gaussian log-likelihood: DIFS + DFFS (Moghaddam & Pentland 1995).

With x~ = x - mu, y_i = phi_i^T x~ (i <= M), residual eps^2 = ||x~||^2 - sum y_i^2 and
rho = (1 / (D - M)) sum_{i > M} lambda_i (the mean of all D - M discarded eigenvalues, zeros included):

    log P(x | Omega) = -1/2 (sum_i y_i^2 / lambda_i + eps^2 / rho) - 1/2 sum_i log lambda_i
                       - (D - M)/2 log rho - D/2 log 2 pi
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch._check import check_count, check_floating, check_shape, check_tensor

__all__ = ["EigenBank", "EigenModel", "RatioBank", "log_likelihood_ratio"]

_RHO_FLOOR = 1e-12  # keeps rho positive when the data span the whole space (D - M residual variance zero)
_CPU_SCORE_VALUES = 1 << 22  # RatioBank on the CPU: projections (rows x M) per pass; more leave the cache (12 views
# of 7 x 2,048 candidates in one pass took 86 ms, in passes of at most this many 53 ms)


@dataclass(frozen=True)
class EigenModel:
    """A PCA subspace with the Gaussian density of Moghaddam & Pentland.

    mean: (D,) data mean.
    basis: (D, M) orthonormal principal directions phi, by decreasing eigenvalue.
    eigenvalues: (M,) lambda_1 >= ... >= lambda_M > 0 (sample covariance, N - 1 normalisation).
    rho: () mean of the D - M discarded eigenvalues.
    """

    mean: Tensor
    basis: Tensor
    eigenvalues: Tensor
    rho: Tensor

    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        for name, spec in (("mean", "D"), ("basis", "D M"), ("eigenvalues", "M"), ("rho", "")):
            value = check_tensor(getattr(self, name), name)
            check_shape(value, spec, name, dims)
            check_floating(value, name)
            if value.dtype != self.mean.dtype or value.device != self.mean.device:
                raise ValueError(f"{name}: expected dtype {self.mean.dtype} on {self.mean.device} (that of mean), "
                                 f"got {value.dtype} on {value.device}")
        if not (bool(torch.isfinite(self.mean).all()) and bool(torch.isfinite(self.basis).all())):
            raise ValueError("mean, basis: expected finite values")
        positive = torch.cat([self.eigenvalues, self.rho[None]])
        if not bool(((positive > 0) & (positive < math.inf)).all()):  # a log of each enters the density
            raise ValueError("eigenvalues, rho: expected positive finite variances")

    @classmethod
    def fit(cls, data: Tensor, *, explained_variance: float = 0.8, max_components: int | None = None) -> EigenModel:
        """Fit by SVD of the centred data, in float64; keep the first M components explaining the variance.

        Args:
            data: (N, D) samples, N >= 2.
            explained_variance: keep the smallest M whose eigenvalues sum to at least this share of the total.
            max_components: optional cap on M.

        Returns:
            The model, in the dtype of ``data``.

        References:
            Moghaddam, Pentland. Probabilistic Visual Learning for Object Detection. ICCV 1995.
        """
        check_shape(data, "N D", "data")
        check_floating(data, "data")
        n, d = data.shape
        if n < 2:
            raise ValueError(f"data: expected at least 2 samples, got N={n}")
        if isinstance(explained_variance, bool) or not isinstance(explained_variance, (int, float)) or not (
                0 < explained_variance <= 1):
            raise ValueError(f"explained_variance: expected a share in (0, 1], got {explained_variance!r}")
        if max_components is not None:
            check_count(max_components, "max_components")
        if not torch.isfinite(data).all():
            raise ValueError("data: expected finite values, got NaN or inf")
        x = data.double()
        mean = x.mean(0)
        _, s, vh = torch.linalg.svd(x - mean, full_matrices=False)  # s (min(N, D),), vh (min(N, D), D)
        lam = s.square() / (n - 1)  # (min(N, D),) eigenvalues, the rest are zero
        total = lam.sum()
        if total <= 0:
            raise ValueError("data: all samples are identical; an eigen model needs variation")
        share = torch.cumsum(lam, 0) / total
        m = int((share < explained_variance - 1e-12).sum()) + 1
        m = min(m, int((lam > 0).sum()), d - 1 if d > 1 else 1)
        if max_components is not None:
            m = max(1, min(m, int(max_components)))
        rho = ((total - lam[:m].sum()) / (d - m)).clamp_min(_RHO_FLOOR) if d > m else lam.new_tensor(_RHO_FLOOR)
        dt = data.dtype
        return cls(mean.to(dt), vh[:m].T.contiguous().to(dt), lam[:m].to(dt), rho.to(dt))

    @property
    def dim(self) -> int:
        """Data dimension D."""
        return self.mean.shape[0]

    @property
    def num_components(self) -> int:
        """Number of principal components M."""
        return self.eigenvalues.shape[0]

    def coefficients(self, x: Tensor) -> Tensor:
        """(*, M) projections y = phi^T (x - mu) of (*, D) vectors."""
        return (x - self.mean) @ self.basis

    def distances(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """DIFS (*,) = sum y_i^2 / lambda_i and DFFS (*,) = eps^2 of (*, D) vectors."""
        centred = x - self.mean  # (*, D)
        y = centred @ self.basis  # (*, M)
        difs = (y.square() / self.eigenvalues).sum(-1)
        dffs = (centred.square().sum(-1) - y.square().sum(-1)).clamp_min(0)
        return difs, dffs

    def log_likelihood(self, x: Tensor) -> Tensor:
        """(*,) log P(x | model) of (*, D) vectors (module docstring)."""
        check_tensor(x, "x")
        if x.shape[-1] != self.dim:
            raise ValueError(f"x: expected last dimension D={self.dim}, got shape {tuple(x.shape)}")
        difs, dffs = self.distances(x.to(self.mean.dtype))
        d, m = self.dim, self.num_components
        const = (-0.5 * self.eigenvalues.log().sum() - 0.5 * (d - m) * self.rho.log()
                 - 0.5 * d * math.log(2 * math.pi))
        return -0.5 * (difs + dffs / self.rho) + const

    def marginal_log_likelihood(self, x: Tensor, observed: Tensor) -> Tensor:
        """Log density of the observed views of multi-view vectors: the exact marginal of the model's Gaussian.

        The eigen model is a probabilistic PCA Gaussian N(mu, C) with C = Phi (Lambda - rho) Phi^T + rho I (its
        log density over all D entries is ``log_likelihood``). A vector holds V views of D / V entries each
        (view v: entries [v D / V, (v + 1) D / V), the crop layout); the marginal over the views in O is
        N(mu_O, C_OO). With B = Phi_O (Lambda - rho)^(1/2) and d = x_O - mu_O (Woodbury, no D x D matrix):

            d^T C_OO^-1 d = (|d|^2 - z^T (rho I + B^T B)^-1 z) / rho,   z = B^T d
            log det C_OO = (|O| - M) log rho + log det (rho I + B^T B)

        Each view pattern present (at most 2^V - 1 of them) is factored once per call (Cholesky, float64) and
        its vectors solved together: a host sync per pattern, so this is for scoring with missing views, not
        the all-views path (``log_likelihood``, ``RatioBank``).

        Args:
            x: (*, D) vectors, D divisible by V.
            observed: (*, V) bool, the views to keep; at least one per vector.

        Returns:
            (*,) log density of the observed entries (a density over their |O| = D / V x (views in O) entries);
            equal to ``log_likelihood`` where every view is observed.
        """
        check_tensor(x, "x")
        check_tensor(observed, "observed")
        if x.shape[-1] != self.dim:
            raise ValueError(f"x: expected last dimension D={self.dim}, got shape {tuple(x.shape)}")
        check_shape(observed, "* _", "observed")
        if observed.dtype != torch.bool or observed.shape[:-1] != x.shape[:-1]:
            raise ValueError(f"observed: expected a bool (*, V) mask with * = {tuple(x.shape[:-1])}, got "
                             f"{observed.dtype} {tuple(observed.shape)}")
        n_views = observed.shape[-1]
        if n_views < 1 or self.dim % n_views:
            raise ValueError(f"observed: V = {n_views} views must divide D = {self.dim}")
        if not bool(observed.any(-1).all()):
            raise ValueError("observed: expected at least one observed view per vector")
        m, per_view = self.num_components, self.dim // n_views
        obs = observed.reshape(-1, n_views)  # (N, V)
        d = (x.reshape(-1, n_views, per_view).to(self.mean.dtype)
             - self.mean.reshape(n_views, per_view))  # (N, V, D / V)
        phi = self.basis.reshape(n_views, per_view, m)  # (V, D / V, M)
        keep = obs.to(d.dtype)
        y = torch.einsum("nvd,vdm,nv->nm", d, phi, keep)  # (N, M) Phi_O^T d
        norm2 = (d.square().sum(-1) * keep).sum(-1)  # (N,) |d|^2
        # rho, the mean of the discarded eigenvalues, is at most every kept one: the clamp only absorbs rounding
        scale = (self.eigenvalues - self.rho).clamp_min(0).sqrt().double()  # (M,) (Lambda - rho)^(1/2)
        code = (obs.long() << torch.arange(n_views, device=obs.device)).sum(-1)  # (N,) view pattern
        patterns, which = torch.unique(code, return_inverse=True)  # (P,), (N,)
        bits = ((patterns[:, None] >> torch.arange(n_views, device=obs.device)) & 1).double()  # (P, V)
        gram = torch.einsum("vdm,vdk->vmk", phi.double(), phi.double())  # (V, M, M) per view Phi_v^T Phi_v
        inner = scale[:, None] * torch.einsum("pv,vmk->pmk", bits, gram) * scale  # (P, M, M) B^T B
        rho = self.rho.double()
        chol = torch.linalg.cholesky(inner + rho * torch.eye(m, dtype=torch.float64, device=inner.device))
        logdet = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)  # (P,) log det (rho I + B^T B)
        z = y.double() * scale  # (N, M)
        explained = z.new_empty(z.shape[0])  # (N,) z^T (rho I + B^T B)^-1 z
        for p in range(patterns.numel()):  # the view patterns present (at most 2^V - 1), one solve each
            sel = (which == p).nonzero()[:, 0]
            zp = z.index_select(0, sel)  # (n_p, M)
            explained[sel] = (zp * torch.cholesky_solve(zp.t(), chol[p]).t()).sum(-1)
        quad = (norm2.double() - explained) / rho  # (N,)
        entries = bits.sum(-1)[which] * per_view  # (N,) |O|
        logp = -0.5 * (quad + (entries - m) * rho.log() + logdet[which] + entries * math.log(2 * math.pi))
        return logp.to(self.mean.dtype).reshape(x.shape[:-1])

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> EigenModel:
        """A copy on ``device`` / in ``dtype``."""
        return EigenModel(*(t.to(device=device, dtype=dtype) for t in (self.mean, self.basis, self.eigenvalues,
                                                                         self.rho)))

    def state_dict(self) -> dict[str, Tensor]:
        """Flat dict of tensors."""
        return {"mean": self.mean, "basis": self.basis, "eigenvalues": self.eigenvalues, "rho": self.rho}

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor]) -> EigenModel:
        """Inverse of ``state_dict``."""
        missing = {"mean", "basis", "eigenvalues", "rho"} - set(state)
        if missing:
            raise ValueError(f"state: missing eigen model keys {sorted(missing)}")
        return cls(state["mean"], state["basis"], state["eigenvalues"], state["rho"])


def log_likelihood_ratio(x: Tensor, limb: EigenModel, background: EigenModel) -> Tensor:
    """(*,) log P(x | limb) - log P(x | background) of (*, D) vectors (Bhatia et al. 2004, Eq. 9, in logs)."""
    return limb.log_likelihood(x) - background.log_likelihood(x)


@dataclass(frozen=True)
class EigenBank:
    """L eigen models of one dimension D, zero-padded to a common M, so that all limbs score in one batch (derived
    from the models: ``LimbModels`` stacks it again on ``to``, so it has no ``to`` of its own).

    mean: (L, D).
    basis: (L, D, M) principal directions, zero columns past each model's own M.
    inv_eigenvalues: (L, M) 1 / lambda, zero past each model's own M.
    rho: (L,) mean discarded eigenvalue.
    const: (L,) -1/2 sum log lambda - (D - M_l)/2 log rho - D/2 log 2 pi, each model's own M_l.
    """

    mean: Tensor
    basis: Tensor
    inv_eigenvalues: Tensor
    rho: Tensor
    const: Tensor

    @classmethod
    def stack(cls, models: list[EigenModel] | tuple[EigenModel, ...]) -> EigenBank:
        """Stack models of equal D."""
        if not models:
            raise ValueError("models: expected at least one EigenModel, got none")
        d = models[0].dim
        if any(m.dim != d for m in models):
            raise ValueError(f"models: expected one dimension D, got {[m.dim for m in models]}")
        width = max(m.num_components for m in models)
        basis = torch.stack([torch.nn.functional.pad(m.basis, (0, width - m.num_components)) for m in models])
        inv = torch.stack([torch.nn.functional.pad(1 / m.eigenvalues, (0, width - m.num_components)) for m in models])
        rho = torch.stack([m.rho for m in models])
        const = torch.stack([-0.5 * m.eigenvalues.log().sum() - 0.5 * (d - m.num_components) * m.rho.log()
                             - 0.5 * d * math.log(2 * math.pi) for m in models])
        return cls(torch.stack([m.mean for m in models]), basis, inv, rho, const)

    @property
    def num_models(self) -> int:
        """L."""
        return self.mean.shape[0]

    def coefficients(self, x: Tensor) -> Tensor:
        """(*, L, N, M) coefficients of (*, L, N, D) vectors, each under its own model (padded columns zero)."""
        return torch.einsum("...lnd,ldm->...lnm", x - self.mean[:, None, :], self.basis)

    def log_likelihood(self, x: Tensor) -> Tensor:
        """(*, L, N) log P of (*, L, N, D) vectors, vector [..., l, n] under model l."""
        check_shape(x, f"* {self.num_models} N {self.mean.shape[1]}", "x")
        centred = x - self.mean[:, None, :]  # (*, L, N, D)
        y2 = torch.einsum("...lnd,ldm->...lnm", centred, self.basis).square()  # (*, L, N, M)
        difs = (y2 * self.inv_eigenvalues[:, None, :]).sum(-1)  # (*, L, N)
        dffs = (centred.square().sum(-1) - y2.sum(-1)).clamp_min(0)
        return -0.5 * (difs + dffs / self.rho[:, None]) + self.const[:, None]


@dataclass(frozen=True)
class RatioBank:
    """Log likelihood ratios of L (limb, background) model pairs in one matmul per batch (derived, as ``EigenBank``).

    With x~ = x - mu, y = phi^T x~ = phi^T x - phi^T mu and ||x~||^2 = ||x||^2 - 2 mu.x + ||mu||^2, both models'
    DIFS and DFFS come from x @ [phi_limb | phi_bg | mu_limb | mu_bg] and ||x||^2, without forming x~.

    weights: (L, D, M1 + M2 + 2) the stacked projections; offsets: (L, M1 + M2 + 2) their values at x = 0
        (-phi^T mu, and for the mean columns ||mu||^2 / -2 so that ||x~||^2 = ||x||^2 - 2 (x.mu - ||mu||^2/2)).
    inv_eigenvalues: (L, M1 + M2); sign: (L, M1 + M2) +1 for limb, -1 for background components.
    rho: (L, 2); const: (L,) const_limb - const_bg; m1: M1.
    """

    weights: Tensor
    offsets: Tensor
    inv_eigenvalues: Tensor
    rho: Tensor
    const: Tensor
    m1: int

    @classmethod
    def pair(cls, limb: EigenBank, background: EigenBank) -> RatioBank:
        """Combine the limb and background banks (same L and D)."""
        if limb.mean.shape != background.mean.shape:
            raise ValueError(f"background: expected banks of one (L, D) = {tuple(limb.mean.shape)}, got "
                             f"{tuple(background.mean.shape)}")
        means = torch.stack([limb.mean, background.mean], -1)  # (L, D, 2)
        weights = torch.cat([limb.basis, background.basis, means], -1)  # (L, D, M1 + M2 + 2)
        proj_mean = torch.cat([torch.einsum("ld,ldm->lm", limb.mean, limb.basis),
                               torch.einsum("ld,ldm->lm", background.mean, background.basis)], -1)
        offsets = torch.cat([-proj_mean, -0.5 * means.square().sum(1)], -1)  # (L, M1 + M2 + 2)
        return cls(weights, offsets, torch.cat([limb.inv_eigenvalues, background.inv_eigenvalues], -1),
                   torch.stack([limb.rho, background.rho], -1), limb.const - background.const, limb.basis.shape[2])

    def _reductions(self) -> Tensor:
        """(L, 4, M1 + M2) rows that sum y^2 / lambda (limb, background), then y^2 (limb, background)."""
        inv = self.inv_eigenvalues  # (L, M1 + M2)
        limb = torch.arange(inv.shape[1], device=inv.device) < self.m1
        which = torch.stack([limb, ~limb]).to(inv.dtype)  # (2, M1 + M2)
        return torch.cat([inv[:, None] * which, which.expand(inv.shape[0], -1, -1)], 1)

    def log_ratio(self, x: Tensor) -> Tensor:
        """(*, L, N) log P(x | limb l) - log P(x | background l) of (*, L, N, D) vectors."""
        check_shape(x, f"* {self.weights.shape[0]} N {self.weights.shape[1]}", "x")
        return self.log_ratio_views(x[None])

    def log_ratio_views(self, views: Tensor) -> Tensor:
        """``log_ratio`` of vectors stored in P blocks (the views of ``crops.crop_views``), (P, *, L, N, D / P):
        block p holds entries [p D / P, (p + 1) D / P) of every vector. One matmul per block (the block read
        transposed, no copy)."""
        n_limbs, d, m = self.weights.shape
        check_shape(views, f"P * {n_limbs} N _", "views")
        p = views.shape[0]
        if p * views.shape[-1] != d:
            raise ValueError(f"views: expected blocks of D / P = {d} / {p} entries, got {views.shape[-1]}")
        lead, n = views.shape[1:-3], views.shape[-2]
        batch = math.prod(lead) * n_limbs
        if views.device.type == "cpu" and lead and lead[0] > 1 and batch * n * m > _CPU_SCORE_VALUES:
            step = max(1, lead[0] * _CPU_SCORE_VALUES // (batch * n * m))  # passes over the first lead dimension
            return torch.cat([self.log_ratio_views(views[:, i : i + step]) for i in range(0, lead[0], step)])
        # Points along the last axis, (batch, M + 2, N): the projections' rows and every reduction over them run
        # on contiguous rows of N, and the reductions' matmul has N columns (with the points as rows it had 4: slow).
        # The same memory layout for every batch and pass (BLAS picks its kernel by the operands' strides too, and
        # kernels round differently): a batch's values do not depend on what else it is scored with.
        weights = self.weights.transpose(1, 2).reshape(n_limbs, m, p, d // p)  # (L, M + 2, P, D / P)
        weights = weights.expand(*lead, -1, -1, -1, -1).reshape(batch, m, p, d // p).contiguous()
        offsets = self.offsets[..., None].expand(*lead, -1, -1, 1).reshape(batch, m, 1)  # broadcast over N
        block = views[0].reshape(batch, n, -1)
        proj = torch.baddbmm(offsets, weights[:, :, 0], block.transpose(1, 2))  # (batch, M + 2, N)
        norm2 = torch.linalg.vector_norm(block, dim=-1).square()  # (batch, N); one pass, no x * x temporary
        for i in range(1, p):  # accumulate block by block inside the matmul (norm2 out of place: autograd)
            block = views[i].reshape(batch, n, -1)
            proj.baddbmm_(weights[:, :, i], block.transpose(1, 2))
            norm2 = norm2 + torch.linalg.vector_norm(block, dim=-1).square()
        # (batch, M1 + M2, N), squared in place unless autograd needs the projections (one 11 MB temporary less at
        # the default 4 views x 7 limbs x 2,048 candidates); the mean's two rows below it stay as they are
        y2 = proj[:, :-2].square() if proj.requires_grad else proj[:, :-2].square_()
        # both models' sums of y^2 / lambda and of y^2 in one product with (L, 4, M1 + M2) rows
        reductions = self._reductions().to(y2.dtype).expand(*lead, -1, -1, -1).reshape(batch, 4, m - 2)
        sums = torch.bmm(reductions, y2).reshape(*lead, n_limbs, 4, n)  # (*, L, 4, N)
        centred2 = norm2.reshape(*lead, n_limbs, 1, n) - 2 * proj[:, -2:].reshape(*lead, n_limbs, 2, n)  # ||x - mu||^2
        dffs = (centred2 - sums[..., 2:, :]).clamp_min(0)
        logp = -0.5 * (sums[..., :2, :] + dffs / self.rho[..., None])  # (*, L, 2, N)
        return logp[..., 0, :] - logp[..., 1, :] + self.const[:, None]
