"""EM for per-pixel Gaussian mixtures over colour: every pixel of every view at once, in chunks of pixels.

References:
    Stauffer, Grimson. Adaptive background mixture models for real-time tracking, CVPR 1999.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from limbtorch._check import check_count, check_positive

_VAR_FLOOR = "a positive finite variance"  # what var_floor must be
_LOG_2PI = math.log(2.0 * math.pi)


def _check_fit_args(n_frames: int, components: int, iters: int, tol: float, var_floor: float,
                    chunk_pixels: int, init: str) -> None:
    check_count(components, "components")
    if n_frames < components:
        raise ValueError(f"frames: expected at least components={components} background frames, got {n_frames}")
    check_count(iters, "iters", 0)
    if not tol >= 0:
        raise ValueError(f"tol: expected a non-negative number, got {tol}")
    check_positive(var_floor, "var_floor", _VAR_FLOOR)
    check_count(chunk_pixels, "chunk_pixels")
    if init not in ("quantiles", "random"):
        raise ValueError(f"init: expected 'quantiles' or 'random', got {init!r}")


def _features(pixels: Tensor, dtype: torch.dtype) -> Tensor:
    """(A, C, T) uint8 or float pixels -> (A, 2C, T) values squared and plain, in [0, 1], in ``dtype``."""
    n_ch = pixels.shape[1]
    x = pixels.to(dtype)  # (A, C, T), converted contiguously (a strided converting copy is 3x slower)
    if pixels.dtype == torch.uint8:
        x.mul_(1.0 / 255.0)
    feats = torch.empty(pixels.shape[0], 2 * n_ch, pixels.shape[2], dtype=dtype, device=pixels.device)
    feats[:, n_ch:] = x
    torch.mul(x, x, out=feats[:, :n_ch])
    return feats


def _init(feats: Tensor, components: int, var_floor: float, start_idx: Tensor | None
          ) -> tuple[Tensor, Tensor, Tensor]:
    """Starting means (A, G, C), variances (A, G, C) and weights (A, G) from (A, 2C, T) features."""
    n_pix, n_ch, n_frames = feats.shape[0], feats.shape[1] // 2, feats.shape[2]
    x = feats[:, n_ch:]  # (A, C, T)
    if start_idx is None:  # hard assignment by brightness rank: frames sorted, split into G equal groups
        order = x.sum(1).argsort(dim=1, stable=True)  # (A, T): order[p, k] = frame of brightness rank k
        group = torch.arange(n_frames, device=x.device) * components // n_frames  # (T,) group of rank k
        onehot = (group == torch.arange(components, device=x.device)[:, None]).to(feats.dtype)  # (G, T)
        resp = feats.new_zeros(n_pix, components, n_frames)
        resp.scatter_(2, order[:, None].expand(-1, components, -1), onehot.expand(n_pix, -1, -1))  # (A, G, T)
        return _m_step(resp, feats, var_floor, None)
    means = x.gather(2, start_idx[:, None].expand(-1, n_ch, -1)).transpose(1, 2)  # (A, G, C) at G frames
    var = x.var(2, unbiased=False).clamp_min(var_floor)[:, None].expand(-1, components, -1)  # (A, G, C)
    return means.contiguous(), var.contiguous(), x.new_full((n_pix, components), 1.0 / components)


def _fit_pixels(pixels: Tensor, components: int, iters: int, tol: float, var_floor: float,
                start_idx: Tensor | None, dtype: torch.dtype, chunk: int) -> tuple[Tensor, Tensor, Tensor]:
    """EM for (P, C, T) pixels; returns means (P, G, C), variances (P, G, C), weights (P, G) in ``dtype``.

    Each pixel iterates until its own stopping rule. A chunk of ``chunk`` pixels iterates with its features
    cached while at least a quarter of it is still going; the stragglers of all chunks then iterate together,
    so late iterations are a few large operations rather than many tiny ones.
    """
    n_pix, n_ch = pixels.shape[:2]
    means = torch.empty(n_pix, components, n_ch, dtype=dtype, device=pixels.device)
    var, weights = torch.empty_like(means), means.new_empty(n_pix, components)
    prev = means.new_full((n_pix,), -math.inf)
    count = torch.zeros(n_pix, dtype=torch.int64, device=pixels.device)  # EM iterations done per pixel
    stragglers = []
    for s in range(0, n_pix, chunk):  # memory chunks
        feats = _features(pixels[s:s + chunk], dtype)  # (A, 2C, T)
        idx = torch.arange(s, s + feats.shape[0], device=pixels.device)
        params = _init(feats, components, var_floor, None if start_idx is None else start_idx[s:s + chunk])
        means[idx], var[idx], weights[idx] = params
        while idx.numel() * 4 > min(chunk, n_pix - s) and iters > 0:  # EM iterations on the cached features
            going = _em_step(feats, idx, means, var, weights, prev, count, var_floor, tol, iters)
            idx, feats = idx[going], feats[going]
        stragglers.append(idx if iters > 0 else idx[:0])
    active = torch.cat(stragglers)
    while active.numel():  # EM iterations over the stragglers of every chunk, recomputing their features
        going = [_em_step(_features(pixels[a], dtype), a, means, var, weights, prev, count, var_floor, tol, iters)
                 for a in active.split(chunk)]  # memory chunks
        active = active[torch.cat(going)]
    return means, var, weights


def _em_step(feats: Tensor, idx: Tensor, means: Tensor, var: Tensor, weights: Tensor, prev: Tensor,
             count: Tensor, var_floor: float, tol: float, iters: int) -> Tensor:
    """One EM iteration for pixels ``idx`` (features (A, 2C, T)), in place; returns (A,) bool: keep going."""
    sub = (means[idx], var[idx], weights[idx])
    resp, loglik = _e_step(feats, *sub)  # (A, G, T), (A,)
    means[idx], var[idx], weights[idx] = _m_step(resp, feats, var_floor, sub)
    count[idx] += 1
    going = ~(loglik - prev[idx] < tol) & (count[idx] < iters)
    prev[idx] = loglik
    return going


def _e_step(feats: Tensor, means: Tensor, var: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
    """Responsibilities (P, G, T) and mean log-likelihood per frame (P,), computed in the log domain."""
    prec = var.reciprocal()  # (P, G, C)
    coef = torch.cat([-0.5 * prec, prec * means], -1)  # (P, G, 2C)
    const = weights.clamp_min(1e-30).log() - 0.5 * (prec * means.square() + var.log() + _LOG_2PI).sum(-1)
    logp = torch.baddbmm(const[..., None], coef, feats)  # (P, G, T) log w_g + log N(x_t | g)
    log_resp = torch.log_softmax(logp, dim=1)  # (P, G, T)
    loglik = (logp[:, 0] - log_resp[:, 0]).mean(1)  # (P,) logsumexp_g, averaged over frames
    return log_resp.exp_(), loglik


def _m_step(resp: Tensor, feats: Tensor, var_floor: float, old: tuple[Tensor, Tensor, Tensor] | None
            ) -> tuple[Tensor, Tensor, Tensor]:
    """Means, floored variances and weights from responsibilities; empty components keep their old values."""
    n_ch = feats.shape[1] // 2
    count = resp.sum(2)  # (P, G)
    stats = torch.bmm(resp, feats.transpose(1, 2)) / count.clamp_min(1e-12)[..., None]  # (P, G, 2C)
    means = stats[..., n_ch:]
    var = (stats[..., :n_ch] - means.square()).clamp_min(var_floor)  # (P, G, C)
    weights = count / resp.shape[2]  # (P, G)
    if old is not None:
        empty = (count < 1e-6)[..., None]
        means, var = torch.where(empty, old[0], means), torch.where(empty, old[1], var)
    return means.contiguous(), var, weights
