"""Calibrated multi-camera rigs: projection of world points into every view and back-projection of pixels to rays.

Conventions (OpenCV): ``x_cam = R @ x_world + t``; +x right, +y down, +z forward; K in pixels, pixel centres at
integer (u, v), so a view of size (H, W) spans u in [-0.5, W - 0.5] and v in [-0.5, H - 0.5]. Distortion is
OpenCV's Brown-Conrady vector ``(k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4]]])``; the skew entry
``K[0, 1]`` is ignored, as in ``cv2.projectPoints``.

The lens model itself lives in ``limbtorch.lens`` (the same Brown-Conrady model as kornia's
``kornia.geometry.calibration.distort_points``); this is the one place that builds per-pixel rays (``pixel_rays``).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from limbtorch import lens
from limbtorch._check import as_index, check_floating, check_same_device, check_shape, check_tensor
from limbtorch.lens import (
    distort_points,
    fold_radius,
    newton_undistort,
    reprojection_error_px,
)

__all__ = ["MIN_DEPTH_M", "CameraRig", "look_at", "pixel_rays"]

_DIST_SIZES = (4, 5, 8, 12)
MIN_DEPTH_M = 1e-6  # points closer than this to the camera plane are treated as behind it
_UNDISTORT_CHUNK = 1 << 16  # pixels undistorted at a time (cache-sized temporaries, ~3x faster on CPU)
_NEWTON_ITERS = 12  # undistortion: Newton steps from the distorted point; quadratic convergence inside the fold
_NEWTON_ITERS_FIRST = 5  # steps for every pixel; the rest only for pixels not yet converged
_RAY_TOLERANCE_PX = 0.01  # a ray is valid when it reprojects onto its pixel this closely
_RAY_CHUNK = 1 << 16  # pixels back-projected at a time by pixel_rays


@dataclass(frozen=True, eq=False)
class CameraRig:
    """V calibrated cameras.

    Attributes:
        K: (V, 3, 3) intrinsics, pixels.
        dist: (V, P) OpenCV distortion, P in {5, 8, 12} (4 coefficients are padded with k3 = 0).
        R: (V, 3, 3) world-to-camera rotations.
        t: (V, 3) world-to-camera translations, metres.
        image_size: (V, 2) int64, each camera's own (H, W) in pixels.
        names: V camera names, in camera order.

    Derived (not fields): ``valid_radius`` (V,), the normalised undistorted radius beyond which the radial
    distortion folds back on itself (``inf`` when it does not within r = 20, ~87 degrees: the model is not
    checked farther out, and points at any radius are then valid); points beyond it are never valid, since
    the polynomial would map them back into the image.
    """

    K: Tensor
    dist: Tensor
    R: Tensor
    t: Tensor
    image_size: Tensor
    names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        dims: dict[str, int] = {}
        check_shape(self.K, "V 3 3", "K", dims)
        check_shape(self.dist, "V _", "dist", dims)
        check_shape(self.R, "V 3 3", "R", dims)
        check_shape(self.t, "V 3", "t", dims)
        check_floating(self.K, "K")  # first, so that a non-floating K is not reported as the others' dtype
        if self.K.dtype not in (torch.float32, torch.float64):
            raise TypeError(f"K: expected float32 or float64 cameras (the lens model needs the range), got "
                            f"{self.K.dtype}")
        for name in ("dist", "R", "t"):
            value = getattr(self, name)
            check_floating(value, name)
            check_same_device(value, self.K, name, "K")
            if value.dtype != self.K.dtype:
                raise TypeError(f"{name}: expected dtype {self.K.dtype} (that of K), got {value.dtype}")
        n_views = dims["V"]
        if n_views < 1:
            raise ValueError("K: expected at least one camera, got V=0")
        if self.dist.shape[1] not in _DIST_SIZES:
            raise ValueError(f"dist: expected {_DIST_SIZES} coefficients per camera, got {self.dist.shape[1]}")
        if self.dist.shape[1] == 4:
            object.__setattr__(self, "dist", torch.nn.functional.pad(self.dist, (0, 1)))
        if isinstance(self.image_size, (str, bytes)) or self.image_size is None:
            raise TypeError(f"image_size: expected (H, W) or V of them, got {self.image_size!r}")
        size = torch.as_tensor(self.image_size)  # keeps floats as floats, so fractions are caught below
        if size.is_floating_point() and not (torch.isfinite(size) & (size == size.round())).all():
            raise ValueError(f"image_size: expected integer (H, W) pixels, got {size.tolist()}")
        size = size.to(device=self.K.device, dtype=torch.int64)
        if size.shape == (2,):
            size = size.expand(n_views, 2).clone()
        check_shape(size, f"{n_views} 2", "image_size")
        object.__setattr__(self, "image_size", size)
        if isinstance(self.names, str):
            raise TypeError(f"names: expected a sequence of camera names, got the string {self.names!r}")
        names = tuple(self.names) if self.names else tuple(f"cam{i}" for i in range(n_views))
        if len(names) != n_views or len(set(names)) != n_views:
            raise ValueError(f"names: expected {n_views} distinct camera names, got {names}")
        bad = [n for n in names if not isinstance(n, str) or n in ("", ".", "..") or any(c in n for c in "/\\\0")]
        if bad:  # names become file and folder names of saved captures
            raise ValueError(f"names: expected non-empty names without path separators, '.' or '..', got {bad}")
        object.__setattr__(self, "names", names)
        self._validate_values()
        object.__setattr__(self, "_sizes", tuple(tuple(int(v) for v in hw) for hw in size.cpu()))
        object.__setattr__(self, "_valid_radius", fold_radius(self.dist))

    def _validate_values(self) -> None:
        for name in ("K", "dist", "R", "t"):
            if not torch.isfinite(getattr(self, name)).all():
                raise ValueError(f"{name}: expected finite values, got NaN or inf")
        if (self.K[:, 0, 0] <= 0).any() or (self.K[:, 1, 1] <= 0).any():
            raise ValueError(f"K: expected positive focal lengths, got fx={self.K[:, 0, 0].tolist()}, "
                             f"fy={self.K[:, 1, 1].tolist()}")
        eye = torch.eye(3, dtype=self.R.dtype, device=self.R.device)
        orth = (self.R.transpose(1, 2) @ self.R - eye).flatten(1).norm(dim=1)
        det = torch.linalg.det(self.R)
        tol = 1e-4 if self.R.dtype == torch.float64 else 2e-4
        if (orth > tol).any() or ((det - 1).abs() > tol).any():
            raise ValueError(f"R: expected rotation matrices (R^T R = I, det = +1), got ||R^T R - I|| = "
                             f"{orth.tolist()}, det = {det.tolist()}")
        if (self.image_size <= 0).any():
            raise ValueError(f"image_size: expected positive (H, W), got {self.image_size.tolist()}")

    # ------------------------------------------------------------------ properties
    @property
    def num_views(self) -> int:
        """Number of cameras V."""
        return self.K.shape[0]

    def __len__(self) -> int:
        return self.num_views

    @property
    def device(self) -> torch.device:
        """Device of the camera tensors."""
        return self.K.device

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the camera tensors."""
        return self.K.dtype

    @property
    def sizes(self) -> tuple[tuple[int, int], ...]:
        """Each camera's (H, W), as Python ints."""
        return self._sizes  # type: ignore[attr-defined]

    @property
    def max_image_size(self) -> tuple[int, int]:
        """(H, W) of the padded frame that holds every camera's image."""
        return max(h for h, _ in self.sizes), max(w for _, w in self.sizes)

    @property
    def valid_radius(self) -> Tensor:
        """(V,) normalised undistorted radius where the distortion stops being monotonic (inf if not by r = 20)."""
        return self._valid_radius.to(self.K)  # type: ignore[attr-defined]

    @property
    def centers(self) -> Tensor:
        """(V, 3) camera centres in the world frame, metres: ``-R^T t``."""
        return -(self.R.transpose(1, 2) @ self.t[..., None])[..., 0]

    # ------------------------------------------------------------------ geometry
    def own_pixels(self) -> Tensor:
        """(V, H, W) bool: the pixels of the padded frame ((H, W) = ``max_image_size``) inside each camera's image."""
        h, w = self.max_image_size
        rows = torch.arange(h, device=self.device)[None, :, None] < self.image_size[:, 0, None, None]
        cols = torch.arange(w, device=self.device)[None, None, :] < self.image_size[:, 1, None, None]
        return rows & cols

    def corner_radius(self) -> Tensor:
        """(V,) the largest undistorted normalised radius of the padded frame's four corners in each view."""
        h, w = self.max_image_size
        corners = torch.tensor([[-0.5, -0.5], [w - 0.5, -0.5], [-0.5, h - 0.5], [w - 0.5, h - 0.5]], dtype=self.dtype,
                               device=self.device)
        view = torch.arange(self.num_views, device=self.device).repeat_interleave(4)
        return self.undistort(view, corners.repeat(self.num_views, 1)).norm(dim=-1).reshape(-1, 4).amax(1)

    @functools.cached_property
    def distortion_bounds(self) -> tuple[Tensor, Tensor]:
        """Per view, the distortion's largest slope within r_lim and r_lim (``limbtorch.lens.distortion_bounds``),
        each (V,); computed on first use and kept with the rig (rigs are frozen)."""
        return lens.distortion_bounds(self.dist, self.valid_radius, self.corner_radius())

    def to_camera(self, points: Tensor) -> Tensor:
        """World points in every camera's frame, ``R @ x + t``.

        Args:
            points: (*, N, 3) world frame, metres; dtype and device of the rig.

        Returns:
            (*, V, N, 3) camera frames, metres (+z forward).
        """
        check_shape(points, "* N 3", "points")
        self._check_operand(points, "points")
        return torch.einsum("vij,...nj->...vni", self.R, points) + self.t[:, None, :]

    def project(self, points: Tensor, *, within_image: bool = True) -> tuple[Tensor, Tensor, Tensor]:
        """Project world points into every view.

        Args:
            points: (*, N, 3) world frame, metres; dtype and device of the rig.
            within_image: whether ``valid`` also requires the pixel to lie inside the camera's own image.

        Returns:
            pixels: (*, V, N, 2) distorted pixel coordinates (u = column, v = row).
            depth: (*, V, N) z in each camera frame, metres.
            valid: (*, V, N) bool: finite (and not so far out that x + y + z overflows in the camera frame), in
                front of the camera, inside the distortion's monotonic radius, and (``within_image``) inside that
                camera's own image; invalid points get finite pixels.
        """
        check_shape(points, "* N 3", "points")
        self._check_operand(points, "points")
        # Coordinate-major camera frames (*, V, 3, N): each of x, y, z is a contiguous row, so the ~30 elementwise
        # steps below run on contiguous memory (interleaved (N, 3) views made this 5x slower).
        x, y, depth = (torch.einsum("vij,...nj->...vin", self.R, points) + self.t[:, :, None]).unbind(-2)
        # Non-finite points (and ones so far out that x + y + z overflows) are invalid and get no NaN pixels: the sum
        # is finite only when all three are, and then times 0 it is 0 (NaN otherwise), one pass for three isfinite.
        in_front = (depth > MIN_DEPTH_M) & ((x + y + depth) * 0.0 == 0.0)
        inverse = 1.0 / torch.where(in_front, depth, 1.0)  # (*, V, N); behind the camera: the axis point (0, 0, 1)
        x_norm = torch.where(in_front, x, 0.0) * inverse  # undistorted normalised coordinates
        y_norm = torch.where(in_front, y, 0.0) * inverse
        radius2 = x_norm * x_norm + y_norm * y_norm  # (*, V, N)
        xd, yd = distort_points(x_norm, y_norm, tuple(self.dist[:, None].unbind(-1)))
        f, c = self.K[:, None, [0, 1], [0, 1]], self.K[:, None, :2, 2]  # (V, 1, 2) each
        u, v = xd * f[..., 0] + c[..., 0], yd * f[..., 1] + c[..., 1]  # (*, V, N); not addcmul, which fuses
        valid = in_front & (radius2 <= self.valid_radius[:, None].square())
        if within_image:
            valid &= self._inside(u, v)
        # Points so far off axis that the polynomial overflows (1e30 m sideways in float32) are invalid; their
        # pixels become (-1, -1), outside every image, rather than NaN.
        pixels = torch.stack([u, v], -1)  # (*, V, N, 2)
        return torch.where(torch.isfinite(pixels), pixels, -1.0), depth, valid

    def inside(self, pixels: Tensor) -> Tensor:
        """Whether pixels lie inside each camera's own image.

        Args:
            pixels: (*, V, N, 2) pixel coordinates (u, v).

        Returns:
            (*, V, N) bool.
        """
        check_shape(pixels, f"* {self.num_views} N 2", "pixels")
        return self._inside(pixels[..., 0], pixels[..., 1])

    def _inside(self, u: Tensor, v: Tensor) -> Tensor:
        """(*, V, N) bool: pixel coordinates u, v (*, V, N) inside each camera's own image."""
        hw = self.image_size.to(u.dtype)[:, None, :]  # (V, 1, 2)
        return (u >= -0.5) & (v >= -0.5) & (u <= hw[..., 1] - 0.5) & (v <= hw[..., 0] - 0.5)

    def rays(self, view: Tensor, pixels: Tensor, *, return_valid: bool = False
             ) -> tuple[Tensor, Tensor] | tuple[Tensor, Tensor, Tensor]:
        """Back-project pixels to world rays, undoing lens distortion.

        Pixels beyond the distortion's fold (strong barrel models often fold before the image corners, so no
        point in front of the camera projects there) get the ray at the fold radius, the nearest the model can
        reach, and are flagged by ``return_valid``.

        Args:
            view: (N,) int64 camera index of each pixel.
            pixels: (N, 2) distorted pixel coordinates (u, v) in that camera.
            return_valid: also return whether each ray reprojects onto its pixel (within 0.01 px).

        Returns:
            origins: (N, 3) camera centres, world frame, metres.
            directions: (N, 3) unit ray directions, world frame.
            valid: (N,) bool, only with ``return_valid``.
        """
        view = self._check_view_pixels(view, pixels)
        xy, residual_px = self._undistort(view, pixels)  # (N, 2) normalised, (N,)
        d_cam = torch.cat([xy, torch.ones_like(xy[:, :1])], dim=-1)  # (N, 3)
        d_world = torch.einsum("nji,nj->ni", self.R[view], d_cam)  # R^T d, (N, 3)
        origins, directions = self.centers[view], torch.nn.functional.normalize(d_world, dim=-1)
        if return_valid:
            return origins, directions, residual_px <= _RAY_TOLERANCE_PX
        return origins, directions

    def undistort(self, view: Tensor, pixels: Tensor) -> Tensor:
        """Undistorted normalised image coordinates of pixels (the inverse of ``project``'s lens model).

        Newton's method on the forward Brown-Conrady model with its analytic Jacobian, started at the distorted
        point and kept inside the monotonic radius, so it converges where kornia's fixed-point
        ``undistort_points`` cycles (kornia issue #4285). Pixels beyond the fold get about the point at the fold radius
        in their own direction, the nearest the model reaches (``rays(..., return_valid=True)`` flags them).

        Args:
            view: (N,) int64 camera index of each pixel.
            pixels: (N, 2) distorted pixel coordinates.

        Returns:
            (N, 2) normalised coordinates ``(x/z, y/z)`` in the camera frame.
        """
        return self._undistort(self._check_view_pixels(view, pixels), pixels)[0]

    def _check_view_pixels(self, view: Tensor, pixels: Tensor) -> Tensor:
        """Validate ``rays``/``undistort`` inputs; return ``view`` as int64."""
        dims = check_shape(view, "N", "view")
        check_shape(pixels, "N 2", "pixels", dims)
        view = as_index(view, "view")
        self._check_operand(pixels, "pixels")
        check_same_device(view, pixels, "view", "pixels")
        if view.numel() and ((view < 0) | (view >= self.num_views)).any():
            raise ValueError(f"view: expected camera indices in [0, {self.num_views}), got out-of-range values")
        return view

    def _undistort(self, view: Tensor, pixels: Tensor) -> tuple[Tensor, Tensor]:
        """Newton undistortion; returns (N, 2) normalised points and (N,) reprojection residual in pixels.

        Runs in chunks of ``_UNDISTORT_CHUNK`` pixels so the Newton temporaries stay in cache.
        """
        parts = [self._undistort_chunk(view[i : i + _UNDISTORT_CHUNK], pixels[i : i + _UNDISTORT_CHUNK])
                 for i in range(0, max(view.shape[0], 1), _UNDISTORT_CHUNK)]
        return torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts])

    def _undistort_chunk(self, view: Tensor, pixels: Tensor) -> tuple[Tensor, Tensor]:
        K, dist = self.K[view], self.dist[view]  # (N, 3, 3), (N, P)
        f, c = torch.stack([K[:, 0, 0], K[:, 1, 1]], -1), K[:, :2, 2]  # (N, 2)
        t = (pixels - c) / f  # (N, 2) distorted normalised coordinates
        coeffs = dist.unbind(-1)
        r_max = self.valid_radius[view] * (1 - 1e-6)  # (N,)
        x, y = newton_undistort(t[:, 0], t[:, 1], t[:, 0], t[:, 1], coeffs, r_max, _NEWTON_ITERS_FIRST)
        residual = reprojection_error_px(x, y, t, coeffs, f)
        # Most pixels have converged; iterate on the others only (one host sync, outside the detection path).
        done_px = 1e-9 if t.dtype == torch.float64 else 1e-4  # what the dtype's rounding allows
        slow = (residual > done_px).nonzero()[:, 0]
        if slow.numel():
            sub = tuple(k[slow] for k in coeffs)
            xs, ys = newton_undistort(x[slow], y[slow], t[slow, 0], t[slow, 1], sub, r_max[slow],
                             _NEWTON_ITERS - _NEWTON_ITERS_FIRST)
            x, y = x.index_put((slow,), xs), y.index_put((slow,), ys)
            residual = residual.index_put((slow,), reprojection_error_px(xs, ys, t[slow], sub, f[slow]))
        # Beyond the fold there is no solution and Newton can settle anywhere on the fold circle (even opposite
        # the pixel); the nearest reachable point is, up to the small tangential terms, the fold radius in the
        # pixel's own direction. Keep whichever of the two reprojects closer.
        # (No fold: r_max is inf, and the fold branch is computed at radius 0 and never used, so that autograd
        # sees no 0 * inf; at the principal point the norm is taken of (1, 0), with the same purpose.)
        folds = torch.isfinite(r_max)
        centre = (t * t).sum(-1) == 0
        norm = torch.where(centre, 1e-30, torch.where(centre[:, None], 1.0, t).norm(dim=-1))
        fold = t * (torch.where(folds, r_max, 0.0) / norm)[:, None]  # (N, 2)
        fold_residual = reprojection_error_px(fold[:, 0], fold[:, 1], t, coeffs, f)
        use = folds & (fold_residual < residual)  # False where either is NaN: the Newton result stays
        xy = torch.where(use[:, None], fold, torch.stack([x, y], -1))
        return xy, torch.where(use, fold_residual, residual)

    def _check_operand(self, x: Tensor, name: str) -> None:
        check_tensor(x, name)
        check_same_device(x, self.K, name, "the rig")
        if x.dtype != self.dtype:
            raise TypeError(f"{name}: expected dtype {self.dtype} (that of the rig), got {x.dtype}")

    # ------------------------------------------------------------------ conversions
    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> CameraRig:
        """A copy on ``device`` with floating tensors cast to ``dtype`` (either may be None: unchanged)."""
        def cast(x: Tensor) -> Tensor:
            return x.to(device=device, dtype=dtype)

        return CameraRig(cast(self.K), cast(self.dist), cast(self.R), cast(self.t),
                         self.image_size.to(device=device), self.names)

    def select(self, views: list[int] | Tensor) -> CameraRig:
        """A rig of the given cameras, in the given order."""
        idx = torch.as_tensor(views, dtype=torch.int64, device=self.device)
        return CameraRig(self.K[idx], self.dist[idx], self.R[idx], self.t[idx], self.image_size[idx],
                         tuple(self.names[int(i)] for i in idx.cpu()))

    def state_dict(self) -> dict[str, Tensor]:
        """Flat dict of tensors (names as UTF-8 JSON bytes), for safetensors."""
        names = torch.frombuffer(bytearray(json.dumps(list(self.names)).encode()), dtype=torch.uint8)
        return {"K": self.K, "dist": self.dist, "R": self.R, "t": self.t, "image_size": self.image_size,
                "names_json": names.clone()}

    @classmethod
    def from_state_dict(cls, state: dict[str, Tensor]) -> CameraRig:
        """Inverse of ``state_dict``; raises ValueError on a missing key."""
        missing = {"K", "dist", "R", "t", "image_size", "names_json"} - set(state)
        if missing:
            raise ValueError(f"state: missing camera keys {sorted(missing)}")
        names = tuple(json.loads(bytes(state["names_json"].cpu().tolist()).decode()))
        return cls(state["K"], state["dist"], state["R"], state["t"], state["image_size"], names)

    @classmethod
    def from_arrays(cls, K: Any, dist: Any, R: Any, t: Any, image_size: Any,
                    names: list[str] | tuple[str, ...] | None = None, *,
                    dtype: torch.dtype = torch.float64) -> CameraRig:
        """Build a rig from array-likes (numpy, lists) of the field shapes; ``dist`` may be ragged per camera."""
        dist_rows = [list(map(float, torch.as_tensor(d, dtype=torch.float64).flatten())) for d in dist]
        wrong = [len(d) for d in dist_rows if len(d) not in _DIST_SIZES]
        if wrong:  # a short vector padded with zeros would shift coefficients (k3 read as p1)
            raise ValueError(f"dist: expected {', '.join(map(str, _DIST_SIZES))} coefficients per camera, got {wrong}")
        width = max(max(len(d) for d in dist_rows), 5)
        width = next((n for n in _DIST_SIZES if n >= width), width)
        padded = [d + [0.0] * (width - len(d)) for d in dist_rows]
        return cls(torch.as_tensor(K, dtype=dtype).reshape(-1, 3, 3), torch.tensor(padded, dtype=dtype),
                   torch.as_tensor(R, dtype=dtype).reshape(-1, 3, 3), torch.as_tensor(t, dtype=dtype).reshape(-1, 3),
                   torch.as_tensor(image_size, dtype=torch.int64), tuple(names or ()))

    def __repr__(self) -> str:
        return f"CameraRig(V={self.num_views}, names={self.names}, sizes={self.sizes}, dtype={self.dtype})"


def pixel_rays(rig: CameraRig, *, step_px: int = 1) -> tuple[Tensor, Tensor]:
    """Unit world directions through every pixel centre of the padded frame, and whether each is a valid ray.

    ``step_px=1``: ``rig.rays`` of every pixel (in memory chunks), exact. ``step_px > 1``: ``rig.rays`` on a grid
    every ``step_px`` pixels, interpolated bilinearly in between: the undistortion map is smooth, so at 4 px the
    interpolated rays reproject within ~1e-3 px of their pixel centres (the renderer's rays).

    Returns:
        directions (V, H, W, 3), (H, W) = ``rig.max_image_size``, and valid (V, H, W) bool: inside the camera's own
        image and (``step_px=1``) the ray reprojects onto its pixel within 0.01 px, (``step_px > 1``) inside only.
    """
    if not isinstance(rig, CameraRig):
        raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
    if isinstance(step_px, bool) or not isinstance(step_px, int) or step_px < 1:
        raise ValueError(f"step_px: expected a positive int, got {step_px!r}")
    h, w = rig.max_image_size
    v = rig.num_views
    if step_px == 1:
        view = torch.arange(v, device=rig.device).repeat_interleave(h * w)  # (V*H*W,)
        pix = torch.arange(h * w, device=rig.device).repeat(v)
        pixels = torch.stack([pix % w, pix // w], -1).to(rig.dtype)  # (V*H*W, 2) (u, v)
        dirs, ok = [], []
        for s in range(0, view.numel(), _RAY_CHUNK):  # memory chunks
            _, d, good = rig.rays(view[s:s + _RAY_CHUNK], pixels[s:s + _RAY_CHUNK], return_valid=True)
            dirs.append(d)
            ok.append(good)
        return torch.cat(dirs).reshape(v, h, w, 3), torch.cat(ok).reshape(v, h, w) & rig.own_pixels()
    nh, nw = max(2, -(-(h - 1) // step_px) + 1), max(2, -(-(w - 1) // step_px) + 1)
    rows = torch.linspace(0, h - 1, nh, device=rig.device, dtype=rig.dtype)
    cols = torch.linspace(0, w - 1, nw, device=rig.device, dtype=rig.dtype)
    grid_r, grid_c = torch.meshgrid(rows, cols, indexing="ij")
    pix = torch.stack([grid_c, grid_r], -1).reshape(-1, 2)  # (nh*nw, 2) as (u, v)
    view = torch.arange(v, device=rig.device).repeat_interleave(pix.shape[0])
    _, dirs = rig.rays(view, pix.repeat(v, 1))  # (V*nh*nw, 3)
    grid = dirs.reshape(v, nh, nw, 3).permute(0, 3, 1, 2)  # (V, 3, nh, nw)
    if (nh, nw) != (h, w):
        grid = torch.nn.functional.interpolate(grid, size=(h, w), mode="bilinear", align_corners=True)
    dirs = torch.nn.functional.normalize(grid, dim=1)  # (V, 3, H, W)
    return dirs.permute(0, 2, 3, 1).contiguous(), rig.own_pixels()


def look_at(eye: Tensor, target: Tensor, up: Tensor) -> tuple[Tensor, Tensor]:
    """OpenCV extrinsics of cameras at ``eye`` looking at ``target``.

    Args:
        eye: (V, 3) camera centres, world frame, metres.
        target: (V, 3) points each camera looks at.
        up: (3,) world up direction (image rows run against it).

    Returns:
        R: (V, 3, 3), t: (V, 3) with ``x_cam = R @ x_world + t``.
    """
    forward = target - eye
    side = torch.linalg.cross(forward, up.expand_as(forward))
    if bool((forward.norm(dim=-1) == 0).any()) or bool((side.norm(dim=-1) <= 1e-9 * forward.norm(dim=-1)
                                                         * up.norm()).any()):
        raise ValueError("eye, target, up: expected each eye apart from its target and up not along the view")
    z = torch.nn.functional.normalize(forward, dim=-1)  # (V, 3) forward
    x = torch.nn.functional.normalize(torch.linalg.cross(z, up.expand_as(z)), dim=-1)  # right = forward x up
    y = torch.linalg.cross(z, x)  # down
    R = torch.stack([x, y, z], dim=1)  # (V, 3, 3)
    return R, -(R @ eye[..., None])[..., 0]
