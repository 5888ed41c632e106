"""EM for per-pixel Gaussian mixtures over colour: every pixel of every view at once, in chunks of pixels.

Most pixels of an empty scene hold one colour plus sensor noise. A cheap first pass (``_screen``) finds them: one
Gaussian per pixel, and a G-group split of its frames along its main axis of colour variation; only the pixels where
the split is the more likely start get EM. The others are that Gaussian, as G equal components (an EM fixed point:
EM from there would return it unchanged).

References:
    Stauffer, Grimson. Adaptive background mixture models for real-time tracking, CVPR 1999.
"""

from __future__ import annotations

import math
from statistics import NormalDist

import torch
from torch import Tensor

from limbtorch._check import check_count, check_positive

_VAR_FLOOR = "a positive finite variance"  # what var_floor must be
_LOG_2PI = math.log(2.0 * math.pi)
_LOG2_E = 1.0 / math.log(2.0)  # the screen's E-step runs in base 2: exp2 is about twice as fast as exp on CPUs
# Screening chunk: frames x pixels per chunk (2 MiB per float32 (T, pixels) plane). Smaller chunks pay more for the
# ~50 operations per chunk (and their thread synchronisations); larger ones leave the caches: 1/4 and 4x this were
# 10-30 % slower on a 2-core machine.
_SCREEN_VALUES = 1 << 19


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


def _fit_grid(frames: Tensor, components: int, iters: int, tol: float, var_floor: float, chunk: int,
              start_keys: Tensor | None, dtype: torch.dtype) -> tuple[Tensor, Tensor, Tensor]:
    """Mixtures of every pixel of (T, V, C, H, W) frames: means (V, G, C, H, W), variances (V, G, C, H, W), weights
    (V, G, H, W) in ``dtype``. Pixels whose split (``_screen``) beats one Gaussian (by ``tol`` nats per frame) are
    fitted by ``_fit_pixels``; the others are their Gaussian as G equal components. ``start_keys`` (V*H*W, T):
    random keys for init="random" (the G smallest of a pixel's give its starting frames), None for quantiles."""
    n_frames, n_views, n_ch, height, width = frames.shape
    n_pix = height * width
    flat = frames.reshape(n_frames, n_views, n_ch, n_pix)  # a view of contiguous frames
    mean = frames.new_empty((n_views, n_ch, n_pix), dtype=dtype)
    var = torch.empty_like(mean)
    split = torch.zeros(n_views, n_pix, dtype=torch.bool, device=frames.device)
    step = max(1, min(chunk, _SCREEN_VALUES // n_frames) // n_views)  # pixels of each view per chunk
    # the chunks' temporaries, allocated once: fresh large buffers would cost a page fault per 4 KiB on first touch
    work = mean.new_empty(_screen_values(n_frames, n_views, n_ch, min(step, n_pix), components))
    for s in range(0, n_pix, step):  # memory chunks
        mean[..., s:s + step], var[..., s:s + step], split[:, s:s + step] = _screen(
            flat[..., s:s + step], var_floor, components, tol, work)
    means = mean[:, None].repeat(1, components, 1, 1)  # (V, G, C, P)
    variances = var[:, None].repeat(1, components, 1, 1)
    weights = mean.new_full((n_views, components, n_pix), 1.0 / components)  # (V, G, P)
    idx = split.flatten().nonzero()[:, 0]  # (P',) view * P + pixel, the pixels EM fits: one host sync
    if idx.numel():
        view, pix = idx // n_pix, idx % n_pix
        start = None
        if start_keys is not None:  # (P', G) distinct frames, the G smallest keys of each pixel
            start = start_keys[idx.to(start_keys.device)].argsort(dim=1)[:, :components].to(frames.device)
        fitted = _fit_pixels(flat.permute(1, 3, 2, 0)[view, pix], components, iters, tol, var_floor, start, dtype,
                             chunk)  # (P', G, C), (P', G, C), (P', G) from (P', C, T) pixels
        means.permute(0, 3, 1, 2)[view, pix] = fitted[0]
        variances.permute(0, 3, 1, 2)[view, pix] = fitted[1]
        weights.permute(0, 2, 1)[view, pix] = fitted[2]
    return (means.view(n_views, components, n_ch, height, width),
            variances.view(n_views, components, n_ch, height, width), weights.view(n_views, components, height, width))


def _screen_values(n_frames: int, n_views: int, n_ch: int, n_pix: int, components: int) -> int:
    """Size of ``_screen``'s work buffer for (T, V, C, a) chunks: two (T, V, C, a), one (G, T, V, a), two (T, V, a)."""
    return (2 * n_ch + components + 2) * n_frames * n_views * n_pix


def _screen(x: Tensor, var_floor: float, components: int, margin: float, work: Tensor
            ) -> tuple[Tensor, Tensor, Tensor]:
    """One Gaussian per pixel, and whether a G-group split of its frames along its main axis is the more likely start.

    Frame t of a pixel falls in group k when its deviation along the pixel's main axis of colour variation,
    b_t = u . (x_t - mean) (``_main_axis``), lies between z_k s and z_{k+1} s, with z_k = Phi^-1(k / G) the standard
    normal quantiles and s the rms of b: about G equal groups for one Gaussian, the modes' frames apart for several
    (also modes of one brightness and two hues). The groups' shares and means with their pooled within-group
    variance (floored) make a G-component mixture; one E-step gives its mean log-likelihood per frame, which is
    compared with the single Gaussian's (closed form). Works on pixels innermost (the frames' own layout: no
    transposing copy), in grey levels for uint8 frames (the comparison is the same in any unit).

    Args:
        x: (T, V, C, a) frames of a pixels of every view, uint8 or float in [0, 1].
        var_floor: lower bound of the variances (values in [0, 1]).
        components: G.
        margin: nats per frame by which the split must beat the Gaussian.
        work: flat buffer of at least ``_screen_values`` elements, in the arithmetic's dtype: the temporaries.

    Returns:
        mean (V, C, a), variance (V, C, a) (floored at ``var_floor``), values in [0, 1], in ``work``'s dtype; and
        (V, a) bool: the split's mean log-likelihood per frame beats the Gaussian's by more than ``margin`` nats.
    """
    n_frames, n_views, n_ch, n_pix = x.shape
    plane = n_frames * n_views * n_pix
    d, sq = work[:2 * n_ch * plane].view(2, n_frames, n_views, n_ch, n_pix)  # (T, V, C, a) each
    logp = work[2 * n_ch * plane:(2 * n_ch + components) * plane].view(components, n_frames, n_views, n_pix)
    b, tmp = work[(2 * n_ch + components) * plane:(2 * n_ch + components + 2) * plane].view(2, n_frames, n_views,
                                                                                              n_pix)  # (T, V, a)
    scale = 255.0 if x.dtype == torch.uint8 else 1.0
    floor = var_floor * scale * scale
    d.copy_(x)
    mean = d.mean(0)  # (V, C, a)
    d.sub_(mean)  # deviations
    raw = torch.mul(d, d, out=sq).mean(0)  # (V, C, a) variances, not floored
    var = raw.clamp_min(floor)
    ll_one = -0.5 * (var.log() + _LOG_2PI + raw / var).sum(1)  # (V, a) mean log-likelihood per frame
    if components == 1:
        return mean / scale, var / scale**2, torch.zeros_like(ll_one, dtype=torch.bool)
    axis = _main_axis(d, raw, tmp)  # (V, C, a)
    torch.mul(d[:, :, 0], axis[:, 0], out=b)  # (T, V, a) deviations along the axis, channel by channel
    for c in range(1, n_ch):  # (a sum over dim 2 is 10x slower here)
        b.addcmul_(d[:, :, c], axis[:, c])
    spread = torch.mul(b, b, out=tmp).mean(0).sqrt_()  # (V, a)
    # sums of the deviations over the frames in group k or above (k = 0 .. G): counts (G + 1, V, a), (G + 1, V, C, a)
    count = d.new_zeros(components + 1, n_views, n_pix)
    sums = d.new_zeros(components + 1, n_views, n_ch, n_pix)
    count[0] = n_frames  # and the deviations of all frames sum to 0
    for k in range(1, components):  # the G - 1 thresholds
        above = torch.gt(b, NormalDist().inv_cdf(k / components) * spread, out=tmp)  # (T, V, a) 0 / 1
        count[k] = above.sum(0)
        sums[k] = torch.mul(d, above[:, :, None], out=sq).sum(0)
    n_g = count[:-1] - count[1:]  # (G, V, a) frames per group
    w = n_g / n_frames
    m = (sums[:-1] - sums[1:]) / n_g.clamp_min(1.0)[:, :, None]  # (G, V, C, a) group means, relative to the pixel's
    v = (raw - (w[:, :, None] * m.square()).sum(0)).clamp_min_(floor)  # (V, C, a) within-group variance, pooled
    # The split's components share v: log2 w_g N(x_t | g) = log2 w_g - sum_c h (d_tc - m_gc)^2 + const, h = log2 e / 2v.
    # Its term -sum_c h d_tc^2 is the same for every g (it leaves the log-sum-exp over g as it is), so it is added
    # as its mean over the frames, -sum_c h raw.
    h = (0.5 * _LOG2_E) / v  # (V, C, a)
    hm = 2.0 * h * m  # (G, V, C, a)
    const = w.clamp_min(1e-30).log() * _LOG2_E - (h * m.square()).sum(2)  # (G, V, a)
    torch.addcmul(const[:, None], d[None, :, :, 0], hm[:, None, :, 0], out=logp)  # (G, T, V, a)
    for c in range(1, n_ch):  # the other colour channels
        logp.addcmul_(d[None, :, :, c], hm[:, None, :, c])
    top = torch.amax(logp, 0, out=tmp)  # (T, V, a)
    lse = torch.sum(logp.sub_(top).exp2_(), 0, out=b).log2_().add_(top).mean(0) - (h * raw).sum(1)  # (V, a) base 2
    ll_split = lse * math.log(2.0) - 0.5 * (v.log() + _LOG_2PI).sum(1)  # (V, a)
    return mean / scale, var / scale**2, ll_split > ll_one + margin


def _main_axis(d: Tensor, raw: Tensor, tmp: Tensor) -> Tensor:
    """(V, C, a) unit vectors u along which the (T, V, C, a) deviations ``d`` vary most: the first principal axis of
    each pixel's C x C covariance, by three power iterations from its column of the most variable channel (which
    is not orthogonal to the axis). ``raw``: (V, C, a) variances; ``tmp``: a (T, V, a) buffer. Zero for a constant
    pixel."""
    n_views, n_ch, n_pix = raw.shape
    if n_ch == 1:
        return torch.ones_like(raw)
    cov = raw.new_empty(n_views, n_ch, n_ch, n_pix)  # (V, C, C, a)
    for c in range(n_ch):  # the channel pairs
        cov[:, c, c] = raw[:, c]
        for e in range(c + 1, n_ch):
            cov[:, c, e] = cov[:, e, c] = torch.mul(d[:, :, c], d[:, :, e], out=tmp).mean(0)
    axis = cov.gather(2, raw.max(1).indices[:, None, None].expand(-1, n_ch, 1, -1))[:, :, 0]  # (V, C, a)
    for _ in range(3):  # power iterations
        axis = (cov * axis[:, None]).sum(2)
        axis = axis / axis.square().sum(1, keepdim=True).sqrt_().clamp_min_(1e-30)  # (norm(dim=1): 50x slower here)
    return axis
