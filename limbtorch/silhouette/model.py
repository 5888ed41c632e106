"""Silhouettes: a per-pixel mixture of Gaussians over colour, fitted by EM to frames of the empty scene.

The background of every pixel of every view is a mixture of G Gaussians with diagonal covariance over the C
colour channels (Bhatia et al. 2004, section 4: three components, fitted by EM). The foreground likelihood is
uniform over the value range [0, 1]^C (density 1), and a pixel is foreground where
``prior_fg * 1 >= (1 - prior_fg) * p(x | background)`` (the paper's ``P(fg) >= P(bg)``, equal priors).

Values are in [0, 1] inside (uint8 frames are divided by 255), so log-likelihoods are log densities over the
unit cube.

References:
    Bhatia, Sigal, Isard, Black. 3D Human Limb Detection using Space Carving and Multi-view Eigen Models, 2004.
    Stauffer, Grimson. Adaptive background mixture models for real-time tracking, CVPR 1999.
    OpenCV ``createBackgroundSubtractorMOG2`` (Zivkovic 2004), the adaptive alternative used for comparison.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import torch
from torch import Tensor

from limbtorch._check import as_generator, check_positive, check_shape, check_tensor, check_unit_range
from limbtorch.silhouette._mixture import _LOG_2PI, _VAR_FLOOR, _check_fit_args, _fit_grid
from limbtorch.silhouette.cleanup import _check_cleanup, clean_masks

__all__ = ["BackgroundModel"]

_FORMAT = "limbtorch-background"
_VERSION = 1
_DEFAULT_VAR_FLOOR = (2.0 / 255.0) ** 2  # std of 2 grey levels: noise-free pixels must not collapse to zero
_DEFAULT_CHUNK_PIXELS = 1 << 14  # pixels per EM step: big enough that per-operation overhead is small
_FG_CHUNK_VALUES = 1 << 22  # foreground: frames per chunk so that (b, V, C, H, W) holds about this many values
_COMPACT_ON_CPU = True  # CPU: full mixtures only where needed (a host sync); False = the accelerator path
_SHADOW_TB = 16.0  # shadow test: squared Mahalanobis distance bound (MOG2's varThreshold default, 4 sigma)


@dataclass(frozen=True, eq=False)
class BackgroundModel:
    """Per-pixel Gaussian mixtures of the empty scene, for every view.

    Attributes:
        means: (V, G, C, H, W) component means, values in [0, 1].
        variances: (V, G, C, H, W) diagonal variances, >= ``var_floor``.
        weights: (V, G, H, W) mixture weights, summing to 1 over G.
        var_floor: the variance floor used when fitting (values in [0, 1], so 1/255 is one grey level).
    """

    means: Tensor
    variances: Tensor
    weights: Tensor
    var_floor: float = _DEFAULT_VAR_FLOOR

    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        check_shape(self.means, "V G C H W", "means", dims)
        check_shape(self.variances, "V G C H W", "variances", dims)
        check_shape(self.weights, "V G H W", "weights", dims)
        for name in ("means", "variances", "weights"):
            value = getattr(self, name)
            if not value.is_floating_point():
                raise TypeError(f"{name}: expected a floating-point tensor, got dtype {value.dtype}")
            if value.dtype != self.means.dtype or value.device != self.means.device:
                raise ValueError(f"{name}: expected dtype {self.means.dtype} on {self.means.device} (that of "
                                 f"means), got {value.dtype} on {value.device}")
        if dims["C"] not in (1, 3):
            raise ValueError(f"means: expected C = 1 (grey) or 3 (colour) channels, got {dims['C']}")
        check_positive(self.var_floor, "var_floor", _VAR_FLOOR)
        if not bool(torch.isfinite(self.means).all()):
            raise ValueError("means: expected finite values, got NaN or inf")
        if not bool(((self.variances > 0) & (self.variances < math.inf)).all()):
            raise ValueError("variances: expected positive finite values")
        if not bool(((self.weights >= 0) & (self.weights < math.inf)).all()):
            raise ValueError("weights: expected non-negative finite values")

    @cached_property
    def _const(self) -> Tensor:
        """(V, G, H, W) log w - 1/2 sum_c log(2 pi var). This and the caches below are made on first use (inference),
        so that fitting and loading do not pay for them."""
        return self.weights.clamp_min(1e-30).log() - 0.5 * (self.variances.log() + _LOG_2PI).sum(2)

    @cached_property
    def _dominant(self) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Each pixel's dominant component for foreground()'s first test, (x - mu) s = x s - mu s, s = (2 var)^-1/2:
        its log constant (V, H, W), s and s / 255 (V, C, H, W), -mu s (V, C, H, W)."""
        dom = self.weights.max(1, keepdim=True).indices  # (V, 1, H, W) the first heaviest (argmax: 20x slower here)
        pick = dom[:, :, None].expand(-1, -1, self.channels, -1, -1)
        dom_s = (0.5 / self.variances.gather(1, pick)[:, 0]).sqrt()  # (V, C, H, W)
        return self._const.gather(1, dom)[:, 0], dom_s, dom_s / 255.0, -(self.means.gather(1, pick)[:, 0] * dom_s)

    @cached_property
    def _table(self) -> Tensor:
        """(V*H*W, 2GC + 2G) every pixel's parameters in one row, for foreground()'s gathers."""
        v, g, c, h, w = self.means.shape
        rows = torch.cat([self.means.reshape(v, g * c, h * w), (0.5 / self.variances).reshape(v, g * c, h * w),
                          self._const.reshape(v, g, h * w), self.weights.reshape(v, g, h * w)], 1)  # (V, 2GC + 2G, H*W)
        return rows.permute(0, 2, 1).reshape(v * h * w, -1).contiguous()

    # ------------------------------------------------------------------ properties
    @property
    def num_views(self) -> int:
        """Number of views V."""
        return self.means.shape[0]

    @property
    def components(self) -> int:
        """Mixture components per pixel G."""
        return self.means.shape[1]

    @property
    def channels(self) -> int:
        """Colour channels C (1 = grey, 3 = colour)."""
        return self.means.shape[2]

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W) of the frames the model was fitted on."""
        return self.means.shape[3], self.means.shape[4]

    # ------------------------------------------------------------------ fitting
    @classmethod
    def fit(cls, frames: Tensor, components: int = 3, *, iters: int = 100, tol: float = 1e-3,
            var_floor: float = _DEFAULT_VAR_FLOOR, chunk_pixels: int = _DEFAULT_CHUNK_PIXELS,
            init: str = "quantiles", generator: torch.Generator | int | None = None,
            dtype: torch.dtype = torch.float64) -> BackgroundModel:
        """Fit a G-component mixture to every pixel of every view by EM, all pixels at once.

        A first pass over the frames gives every pixel one Gaussian (its mean and floored variance) and a split of
        its frames into G groups along its main axis of colour variation (about equal groups for one Gaussian, the
        modes apart for several).
        Pixels where the split's mixture is more likely than the Gaussian (by more than ``tol`` nats per frame, one
        E-step) are fitted by EM from ``init``; the others, in an empty scene nearly all, are their Gaussian as G
        equal components with weights 1 / G, a fixed point of EM (which would return it unchanged).

        EM runs in ``dtype`` on chunks of ``chunk_pixels`` pixels (the frames stay in their own dtype, so 200
        frames of 4 x 640 x 480 uint8 need 0.7 GiB plus working memory for the pixels EM fits). Each pixel has its
        own stopping rule (mean log-likelihood per frame improved by less than ``tol``), so the result does not
        depend on the chunking or on the order of the pixels.

        Args:
            frames: (T, V, C, H, W) or grey (T, V, H, W) frames of the empty scene, uint8 or float in [0, 1];
                C in {1, 3}.
            components: G, mixture components per pixel (the paper's 3); at most T.
            iters: maximum number of EM iterations.
            tol: stop a pixel when its mean log-likelihood per frame improves by less than this (nats); also the
                margin by which the split must beat one Gaussian for the pixel to get EM.
            var_floor: lower bound of every variance (values in [0, 1]).
            chunk_pixels: pixels per EM chunk (memory only; the result does not depend on it).
            init: EM's start for the pixels it fits: "quantiles" (deterministic: frames sorted by brightness, split
                into G equal groups) or "random" (G distinct random frames per pixel as means, drawn with
                ``generator``).
            generator: random source for ``init="random"``: a ``torch.Generator``, an int seed (for a CPU one),
                or None (a CPU generator seeded 0).
            dtype: arithmetic of the first pass and of EM (float64 by default; float32 is about twice as fast and
                adequate for values in [0, 1] with the default variance floor).

        Returns:
            The fitted model, float32 for uint8 frames, else the frames' dtype, on the frames' device.
        """
        x_all = _as_frames(frames, "frames", None)  # (T, V, C, H, W)
        n_frames, n_views, _, height, width = x_all.shape
        _check_fit_args(n_frames, components, iters, tol, var_floor, chunk_pixels, init)
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype: expected a floating torch.dtype, got {dtype!r}")
        check_unit_range(x_all, "frames")
        out_dtype = torch.float32 if x_all.dtype == torch.uint8 else x_all.dtype
        keys = None
        if init == "random":
            gen = as_generator(0 if generator is None else generator)
            keys = torch.rand(n_views * height * width, n_frames, generator=gen, device=gen.device)  # (V*H*W, T)
        means, variances, weights = _fit_grid(x_all, components, iters, tol, var_floor, chunk_pixels, keys, dtype)
        return cls(means.to(out_dtype), variances.to(out_dtype), weights.to(out_dtype), float(var_floor))

    # ------------------------------------------------------------------ inference
    def log_likelihood(self, frames: Tensor) -> Tensor:
        """Log density of every pixel under its background mixture.

        Args:
            frames: (B, V, C, H, W) or one frame (V, C, H, W); grey models also take (B, V, H, W). uint8 or
                float in [0, 1]; H, W and V those the model was fitted on.

        Returns:
            (B, V, H, W) log p(x | background) (density over [0, 1]^C), in the model's dtype.
        """
        x, _ = self._frames(frames)
        return torch.cat([self._log_density(c) for c in self._chunks(x)], 0)

    def foreground(self, frames: Tensor, *, prior_fg: float = 0.5, shadow_tau: float | None = None,
                   open_px: int = 0, close_px: int = 0, min_blob_px: int = 0) -> Tensor:
        """Foreground masks: P(fg) >= P(bg) with a uniform foreground likelihood over [0, 1]^C.

        Clean-up (all off by default; ``clean_masks``): morphological opening then closing with a square
        structuring element of side ``2 r + 1`` (``kornia.morphology``), then removal of 8-connected foreground
        blobs of fewer than ``min_blob_px`` pixels.

        Args:
            frames: (B, V, C, H, W) or one frame (V, C, H, W); grey models also take (B, V, H, W).
            prior_fg: prior probability of foreground, in (0, 1); the paper's rule is 0.5.
            shadow_tau: None (off, the paper) or the darkest brightness ratio of a shadow, in (0, 1): foreground
                pixels that are a darker copy (ratio in [tau, 1]) of one of their heavy background components,
                within 4 standard deviations, become background (MOG2's shadow test; its default tau is 0.5).
            open_px: opening radius in pixels (removes specks), 0 = off.
            close_px: closing radius in pixels (fills pinholes), 0 = off.
            min_blob_px: remove blobs smaller than this many pixels, 0 = off.

        Returns:
            (B, V, H, W) bool, True = foreground.
        """
        if not 0 < prior_fg < 1:
            raise ValueError(f"prior_fg: expected a probability in (0, 1), got {prior_fg}")
        _check_cleanup(open_px, close_px, min_blob_px)
        x, _ = self._frames(frames)
        log_tau = math.log(prior_fg / (1.0 - prior_fg))  # log p_fg = 0: uniform density 1 on [0, 1]^C
        if shadow_tau is not None and not 0 < shadow_tau < 1:
            raise ValueError(f"shadow_tau: expected None or a ratio in (0, 1), got {shadow_tau}")
        masks = torch.cat([self._is_foreground(c, log_tau, shadow_tau) for c in self._chunks(x)], 0)  # (B, V, H, W)
        return clean_masks(masks, open_px=open_px, close_px=close_px, min_blob_px=min_blob_px)

    def _frames(self, frames: Tensor) -> tuple[Tensor, bool]:
        x = check_tensor(frames, "frames")
        single = x.dim() == (3 if self.channels == 1 else 4)
        if single:
            x = x[None]
        x = _as_frames(x, "frames", self.channels)  # (B, V, C, H, W)
        want = (self.num_views, self.channels, *self.image_size)
        if tuple(x.shape[1:]) != want:
            raise ValueError(f"frames: expected (B, V={want[0]}, C={want[1]}, H={want[2]}, W={want[3]}) as "
                             f"fitted, got {tuple(frames.shape)}")
        if x.device != self.means.device:
            raise ValueError(f"frames: expected device {self.means.device} (that of the model), got {x.device}")
        check_unit_range(x, "frames")
        return x, single

    def _chunks(self, x: Tensor) -> list[Tensor]:
        per = max(1, _FG_CHUNK_VALUES // max(1, math.prod(x.shape[1:])))
        return list(x.split(per, 0)) if x.shape[0] else [x]

    def _values(self, x: Tensor) -> Tensor:
        if x.dtype == torch.uint8:
            return x.to(self.means.dtype).mul_(1.0 / 255.0)
        return x.to(self.means.dtype)

    def _component_logs(self, x: Tensor) -> Tensor:
        """(b, V, G, H, W) log w_g + log N(x | component g)."""
        x = self._values(x)[:, :, None]  # (b, V, 1, C, H, W)
        d = (x - self.means).square_().div_(self.variances)  # (b, V, G, C, H, W)
        return self._const - 0.5 * d.sum(3)  # (b, V, G, H, W)

    def _log_density(self, x: Tensor) -> Tensor:
        return torch.logsumexp(self._component_logs(x), dim=2)  # (b, V, H, W)

    def _is_foreground(self, x: Tensor, log_tau: float, shadow_tau: float | None) -> Tensor:
        """fg iff sum_g exp(l_g) <= tau (tau = prior odds times the uniform density 1), and not a shadow."""
        b, (h, w) = x.shape[0], self.image_size
        if x.device.type == "cpu" and _COMPACT_ON_CPU:
            # A pixel whose dominant component alone exceeds tau is background; only the others (the foreground
            # and the ambiguous, typically a few percent) get the full mixture. Same decisions.
            dom_const, dom_s, dom_s_u8, dom_ms = self._dominant
            scale = dom_s_u8 if x.dtype == torch.uint8 else dom_s
            d = torch.addcmul(dom_ms, x.to(scale.dtype), scale)  # (b, V, C, H, W) = (x - mu) s
            sel = (d.square_().sum(2) >= dom_const - log_tau).flatten().nonzero()[:, 0]  # (M,) a host sync
        else:  # accelerators: every pixel, no sync
            sel = torch.arange(b * self.num_views * h * w, device=x.device)
        out = torch.zeros(b, self.num_views, h, w, dtype=torch.bool, device=x.device)
        if sel.numel():
            values, params = self._gather(x, sel)
            fg = self._log_density_at(values, params) <= log_tau
            if shadow_tau is not None:
                fg &= ~self._shadow_at(values, params, shadow_tau)
            out.view(-1)[sel] = fg
        return out

    def _gather(self, x: Tensor, sel: Tensor) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor]]:
        """Values (M, C) in [0, 1] at flat indices ``sel`` into (b, V, H, W), and their pixels' parameters:
        means (M, G, C), 1 / (2 var) (M, G, C), log constants (M, G), weights (M, G)."""
        g, c = self.components, self.channels
        n_pix = self.image_size[0] * self.image_size[1]
        frame_view, pix = sel // n_pix, sel % n_pix  # (M,)
        flat = (frame_view[:, None] * c + torch.arange(c, device=sel.device)) * n_pix + pix[:, None]  # (M, C)
        values = self._values(x.reshape(-1)[flat])  # (M, C)
        params = self._table.index_select(0, sel % self._table.shape[0])  # (M, 2GC + 2G) one row per pixel
        return values, (params[:, :g * c].view(-1, g, c), params[:, g * c:2 * g * c].view(-1, g, c),
                        params[:, 2 * g * c:2 * g * c + g], params[:, 2 * g * c + g:])

    @staticmethod
    def _log_density_at(values: Tensor, params: tuple[Tensor, Tensor, Tensor, Tensor]) -> Tensor:
        means, half_prec, const, _ = params
        d = (means - values[:, None]).square_().mul_(half_prec)  # (M, G, C)
        return torch.logsumexp(const - d.sum(2), 1)  # (M,)

    @staticmethod
    def _shadow_at(values: Tensor, params: tuple[Tensor, Tensor, Tensor, Tensor], tau: float) -> Tensor:
        """(M,) bool: a darker copy of a background component (MOG2's test, Prati et al. 2003): for some of the
        heaviest components covering 90 % of the weight, x = a mu + e with tau <= a <= 1 and e within
        4 standard deviations (squared Mahalanobis distance < 16 a^2)."""
        means, half_prec, _, weights = params
        den = means.square().sum(-1)  # (M, G)
        a = (means * values[:, None]).sum(-1) / den.clamp_min(1e-12)
        dist = (a[..., None] * means - values[:, None]).square_().mul_(half_prec).sum(-1) * 2  # (M, G)
        order = weights.argsort(-1, descending=True)
        heavy = weights.gather(-1, order)
        eligible = torch.empty_like(heavy, dtype=torch.bool).scatter_(-1, order, heavy.cumsum(-1) - heavy < 0.9)
        return (eligible & (den > 0) & (a >= tau) & (a <= 1) & (dist < _SHADOW_TB * a.square())).any(-1)

    def select(self, views: list[int] | Tensor) -> BackgroundModel:
        """The mixtures of the given views, in the given order (as ``CameraRig.select``)."""
        idx = torch.as_tensor(views, dtype=torch.int64, device=self.means.device)
        return BackgroundModel(self.means[idx], self.variances[idx], self.weights[idx], self.var_floor)

    # ------------------------------------------------------------------ state
    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> BackgroundModel:
        """A copy on ``device`` with parameters cast to ``dtype`` (either may be None: unchanged)."""
        return BackgroundModel(self.means.to(device=device, dtype=dtype),
                               self.variances.to(device=device, dtype=dtype),
                               self.weights.to(device=device, dtype=dtype), self.var_floor)

    def state_dict(self) -> dict[str, Tensor]:
        """Flat dict of tensors (safetensors-ready); ``meta_json`` holds format, version and var_floor."""
        meta = json.dumps({"format": _FORMAT, "version": _VERSION, "var_floor": self.var_floor}).encode()
        return {"means": self.means, "variances": self.variances, "weights": self.weights,
                "meta_json": torch.frombuffer(bytearray(meta), dtype=torch.uint8).clone()}

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor]) -> BackgroundModel:
        """Inverse of ``state_dict``; ValueError on missing keys, a foreign format, an unknown version or
        parameters no model could have (non-finite means, non-positive variances, negative or non-finite weights)."""
        missing = {"means", "variances", "weights", "meta_json"} - set(state)
        if missing:
            raise ValueError(f"state: missing background-model keys {sorted(missing)}")
        raw = state["meta_json"]
        if not isinstance(raw, Tensor) or raw.dtype != torch.uint8 or raw.dim() != 1:
            raise ValueError("state: expected meta_json as a 1-D uint8 tensor (UTF-8 JSON)")
        try:
            meta = json.loads(bytes(raw.cpu().tolist()).decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise ValueError("state: meta_json is not valid JSON") from err
        if not isinstance(meta, dict):
            raise ValueError(f"state: expected meta_json to hold a JSON object, got {type(meta).__name__}")
        if meta.get("format") != _FORMAT:
            raise ValueError(f"state: expected format {_FORMAT!r}, got {meta.get('format')!r}")
        if meta.get("version") != _VERSION:
            raise ValueError(f"state: unsupported background-model version {meta.get('version')!r} "
                             f"(this limbtorch reads version {_VERSION})")
        var_floor = meta.get("var_floor")
        if isinstance(var_floor, bool) or not isinstance(var_floor, (int, float)):
            raise ValueError(f"state: expected a number as meta_json's var_floor, got {var_floor!r}")
        for key in ("means", "variances", "weights"):
            if not isinstance(state[key], Tensor):
                raise ValueError(f"state: expected {key} as a tensor, got {type(state[key]).__name__}")
        return cls(state["means"], state["variances"], state["weights"], float(var_floor))

    def save(self, path: str | Path) -> None:
        """Write the model with safetensors (no pickle)."""
        from safetensors.torch import save_file

        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(state, str(path), metadata={"format": _FORMAT, "version": str(_VERSION)})

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str | None = None) -> BackgroundModel:
        """Read a model written by ``save``; ValueError naming the path for a truncated or foreign file."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            state = load_file(str(path), device=str(device) if device is not None else "cpu")
        except (SafetensorError, OSError, RuntimeError) as err:
            if isinstance(err, FileNotFoundError):
                raise
            raise ValueError(f"{path}: not a readable safetensors file ({err})") from err
        try:
            return cls.from_state_dict(state)
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from err

    def __repr__(self) -> str:
        return (f"BackgroundModel(V={self.num_views}, G={self.components}, C={self.channels}, "
                f"size={self.image_size}, dtype={self.means.dtype})")


# ---------------------------------------------------------------------- helpers
def _as_frames(frames: Tensor, name: str, channels: int | None) -> Tensor:
    """Validate frames and return them as (T, V, C, H, W), dtype unchanged (uint8 or floating)."""
    x = check_tensor(frames, name)
    if x.dtype != torch.uint8 and not x.is_floating_point():
        raise TypeError(f"{name}: expected uint8 or floating-point frames, got dtype {x.dtype}")
    if x.dim() == 4 and channels in (None, 1):
        x = x[:, :, None]
    check_shape(x, "T V C H W", name)
    if 0 in x.shape[1:2] + x.shape[3:]:
        raise ValueError(f"{name}: expected at least one view and non-empty images, got {tuple(frames.shape)}")
    if x.shape[2] not in (1, 3) or (channels is not None and x.shape[2] != channels):
        want = "1 or 3" if channels is None else str(channels)
        raise ValueError(f"{name}: expected C={want} channels in (T, V, C, H, W), got {tuple(frames.shape)}")
    return x
