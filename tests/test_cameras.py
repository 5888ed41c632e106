"""CameraRig: projection against OpenCV, ray round trips, the distortion fold, conventions, conversions, errors."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from kornia.geometry.calibration import distort_points, undistort_points
from safetensors.torch import load_file, save_file

from limbtorch.cameras import CameraRig, look_at
from tests.conftest import assert_close

F64 = torch.float64
# Utrecht cam1 (../shared/data/utrecht/cam1/config.xml), copied by hand: fx, fy, cx, cy; (k1, k2, p1, p2, k3).
UTRECHT_K = (490.756439, 493.263580, 334.690674, 222.398880)
UTRECHT_DIST = (-0.368704915, 0.203186616, 3.26540467e-04, 1.78072587e-05, -0.0712014362)
UTRECHT_SIZE = (486, 644)  # (H, W)
# cv2.undistortPoints run to convergence (its default is 5 fixed-point iterations without a convergence test)
CV2_CONVERGED = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)


# ---------------------------------------------------------------------------------------------------- factories
def make_rig(views: int = 3, *, seed: int = 0, fx: tuple[float, float] = (450.0, 800.0), n_dist: int = 5,
             size: tuple[int, int] = (480, 640), distortion: float = 1.0) -> CameraRig:
    """Random float64 cameras about 4 m from the origin, with Utrecht-strength distortion (scaled by ``distortion``).

    R comes from cv2.Rodrigues of a random rotation vector, so that cv2 and the rig use the same matrix.
    """
    g = torch.Generator().manual_seed(seed)

    def uniform(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=F64)

    rvec = torch.randn(views, 3, generator=g, dtype=F64) * 0.8  # (V, 3)
    R = torch.stack([torch.from_numpy(cv2.Rodrigues(r.numpy())[0]) for r in rvec])  # (V, 3, 3)
    t = torch.stack([uniform(-0.3, 0.3, views), uniform(-0.3, 0.3, views), uniform(3.5, 5.0, views)], -1)
    f = uniform(*fx, views)
    K = torch.zeros(views, 3, 3, dtype=F64)
    K[:, 0, 0], K[:, 1, 1] = f, f * uniform(0.98, 1.02, views)
    K[:, 0, 2], K[:, 1, 2] = size[1] / 2 + uniform(-15, 15, views), size[0] / 2 + uniform(-15, 15, views)
    K[:, 2, 2] = 1
    dist = torch.zeros(views, n_dist, dtype=F64)
    dist[:, 0] = uniform(-0.40, -0.33, views)  # k1, as Utrecht's -0.369
    dist[:, 1] = uniform(0.15, 0.25, views)  # k2, Utrecht 0.203
    dist[:, 2:4] = uniform(-2e-3, 2e-3, views, 2)  # p1, p2
    dist[:, 4] = uniform(-0.08, 0.0, views)  # k3, Utrecht -0.071
    if n_dist >= 8:
        dist[:, 5:8] = uniform(-0.02, 0.02, views, 3)  # k4..k6 (rational model), small
    if n_dist >= 12:
        dist[:, 8:12] = uniform(-1e-3, 1e-3, views, 4)  # s1..s4 (thin prism), small
    return CameraRig(K, dist * distortion, R, t, torch.tensor(size), tuple(f"c{i}" for i in range(views)))


def monotonic_rig(views: int = 3, *, seed: int = 0, n_dist: int = 5) -> CameraRig:
    """Utrecht-strength distortion with focal lengths long enough that the fold lies beyond the image corners.

    fx >= 640 puts the corners of a 640 x 480 image at a distorted normalised radius <= 0.65, below the
    ~0.80 that the fold of these coefficients maps to (checked in the tests with return_valid).
    """
    return make_rig(views, seed=seed, fx=(640.0, 800.0), n_dist=n_dist)


def utrecht_rig(dtype: torch.dtype = F64) -> CameraRig:
    """One camera with Utrecht cam1's intrinsics and distortion, at the origin looking down +z."""
    fx, fy, cx, cy = UTRECHT_K
    K = torch.tensor([[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]], dtype=F64)
    rig = CameraRig(K, torch.tensor([UTRECHT_DIST], dtype=F64), torch.eye(3, dtype=F64)[None],
                    torch.zeros(1, 3, dtype=F64), torch.tensor(UTRECHT_SIZE), ("utrecht1",))
    return rig.to(dtype=dtype)


def simple_rig(views: int = 1, *, size: tuple[int, int] = (480, 640), dist: tuple[float, ...] = (0.0,) * 5
               ) -> CameraRig:
    """Cameras at the origin looking down +z, fx = fy = 500, principal point (320, 240)."""
    K = torch.tensor([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]], dtype=F64).expand(views, 3, 3).clone()
    return CameraRig(K, torch.tensor([dist], dtype=F64).expand(views, -1).clone(),
                     torch.eye(3, dtype=F64).expand(views, 3, 3).clone(), torch.zeros(views, 3, dtype=F64),
                     torch.tensor(size))


def ball_points(n: int, *, seed: int = 1, radius: float = 1.0) -> torch.Tensor:
    """(n, 3) float64 points uniform in a ball about the origin (in front of every make_rig camera)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g, dtype=F64)
    return x / x.norm(dim=-1, keepdim=True) * radius * torch.rand(n, 1, generator=g, dtype=F64) ** (1 / 3)


def image_pixels(size: tuple[int, int], *, steps: int = 9, seed: int = 0, random: int = 50) -> torch.Tensor:
    """(P, 2) float64 pixels over a (H, W) image: a grid spanning [-0.5, W-0.5] x [-0.5, H-0.5] (the exact corners
    of the image's extent among them), the four corner pixel centres, and random pixels."""
    H, W = size
    u = torch.linspace(-0.5, W - 0.5, steps, dtype=F64)
    v = torch.linspace(-0.5, H - 0.5, steps, dtype=F64)
    grid = torch.cartesian_prod(u, v)  # (steps^2, 2)
    corners = torch.tensor([[0, 0], [W - 1, 0], [0, H - 1], [W - 1, H - 1]], dtype=F64)
    g = torch.Generator().manual_seed(seed)
    rand = torch.rand(random, 2, generator=g, dtype=F64) * torch.tensor([W, H], dtype=F64) - 0.5
    return torch.cat([grid, corners, rand])


def cv2_project(rig: CameraRig, points: torch.Tensor) -> torch.Tensor:
    """(V, N, 2) cv2.projectPoints of float64 points into each view of a float64 rig (loop over views)."""
    out = []
    for K, dist, R, t in zip(rig.K, rig.dist, rig.R, rig.t, strict=True):
        rvec = cv2.Rodrigues(R.numpy())[0]
        px, _ = cv2.projectPoints(points.numpy(), rvec, t.numpy(), K.numpy(), dist.numpy())
        out.append(torch.from_numpy(px.reshape(-1, 2)))
    return torch.stack(out)


def cv2_undistort(rig: CameraRig, view: int, pixels: torch.Tensor, criteria: tuple | None = None) -> torch.Tensor:
    """(N, 2) normalised cv2.undistortPoints of pixels of one view (default criteria when None)."""
    src = pixels.numpy().reshape(-1, 1, 2)
    K, dist = rig.K[view].numpy(), rig.dist[view].numpy()
    out = cv2.undistortPoints(src, K, dist) if criteria is None else cv2.undistortPoints(src, K, dist,
                                                                                        criteria=criteria)
    return torch.from_numpy(out.reshape(-1, 2))


def reprojection_px(rig: CameraRig, view: torch.Tensor, xy: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """(N,) px error of the forward model (kornia distort_points, as project uses) at normalised points xy."""
    eye = torch.eye(3, dtype=xy.dtype)[None]
    return (distort_points(xy[:, None], rig.K[view], rig.dist[view], eye)[:, 0] - pixels).norm(dim=-1)


def round_trip_px(rig: CameraRig, view: torch.Tensor, pixels: torch.Tensor, *, seed: int = 0
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays of the pixels, points at random distances along them projected back: (N,) px error, (N,) ray valid."""
    origins, directions, valid = rig.rays(view, pixels, return_valid=True)
    g = torch.Generator().manual_seed(seed)
    s = (0.5 + 5.5 * torch.rand(len(view), 1, generator=g, dtype=F64)).to(rig.dtype)  # (N, 1) metres
    projected, depth, _ = rig.project(origins + s * directions)  # (V, N, 2)
    own = projected[view, torch.arange(len(view))]  # (N, 2) each pixel in its own view
    assert (depth[view, torch.arange(len(view))] > 0).all()
    return (own - pixels).norm(dim=-1), valid


def radial_fold(rig: CameraRig) -> tuple[torch.Tensor, torch.Tensor]:
    """(V,) undistorted fold radius and the (V,) largest distorted normalised radius the radial model reaches."""
    r = rig.valid_radius.to(F64)
    k1, k2, k3 = rig.dist[:, 0].double(), rig.dist[:, 1].double(), rig.dist[:, 4].double()
    r2 = r * r
    return r, r * (1 + r2 * (k1 + r2 * (k2 + r2 * k3)))


# ---------------------------------------------------------------------------------------------------- project
@pytest.mark.parametrize("n_dist", [5, 8, 12])
def test_project_matches_cv2_float64(n_dist: int) -> None:
    rig = make_rig(4, seed=n_dist, n_dist=n_dist)
    points = ball_points(2000)
    pixels, depth, valid = rig.project(points)
    expected = cv2_project(rig, points)
    assert pixels.shape == (4, 2000, 2) and depth.shape == valid.shape == (4, 2000)
    assert (pixels - expected).abs().max() < 1e-3  # the bound; measured ~1e-12 px
    assert (pixels - expected).abs().max() < 1e-8
    assert valid.float().mean() > 0.5  # the comparison covers the image, not only points off it


def test_project_matches_cv2_float32() -> None:
    rig = make_rig(4, seed=7)
    points = ball_points(2000)
    pixels, _, _ = rig.to(dtype=torch.float32).project(points.float())
    assert pixels.dtype == torch.float32
    assert (pixels.double() - cv2_project(rig, points)).abs().max() < 0.05  # the bound for float32


def test_project_depth_is_camera_z() -> None:
    rig = make_rig(3, seed=2)
    points = ball_points(50)
    _, depth, _ = rig.project(points)
    expected = (torch.einsum("vij,nj->vni", rig.R, points) + rig.t[:, None])[..., 2]  # (V, N)
    assert_close(depth, expected)


def test_project_batched_matches_loop() -> None:
    rig = make_rig(3, seed=3)
    points = ball_points(60).reshape(2, 3, 10, 3)  # (2, 3, N, 3)
    pixels, depth, valid = rig.project(points)
    assert pixels.shape == (2, 3, 3, 10, 2) and valid.shape == (2, 3, 3, 10)
    for i in range(2):
        for j in range(3):
            p, d, v = rig.project(points[i, j])
            assert_close(pixels[i, j], p, rtol=0, atol=1e-9)  # einsum may sum in another order: not bit-equal
            assert_close(depth[i, j], d, rtol=0, atol=1e-12)
            assert torch.equal(valid[i, j], v)


def test_project_empty() -> None:
    pixels, depth, valid = make_rig(2).project(torch.zeros(0, 3, dtype=F64))
    assert pixels.shape == (2, 0, 2) and depth.shape == (2, 0) and valid.dtype == torch.bool


def test_project_gradcheck() -> None:
    rig = make_rig(2, seed=4)
    points = ball_points(5).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: rig.project(p)[0], (points,))
    assert torch.autograd.gradcheck(lambda p: rig.project(p)[1], (points,))


def test_project_non_finite_points_are_invalid() -> None:
    rig = simple_rig()
    points = torch.tensor([[float("nan"), 0, 1], [0, 0, float("inf")], [0, 0, 2]], dtype=F64)
    assert rig.project(points)[2].tolist() == [[False, False, True]]


# ---------------------------------------------------------------------------------------------------- rays
@pytest.mark.parametrize("n_dist", [5, 12])
def test_rays_round_trip_whole_image(dtype: torch.dtype, n_dist: int) -> None:
    rig64 = monotonic_rig(3, seed=11, n_dist=n_dist)
    pixels = image_pixels(rig64.sizes[0])
    view = torch.arange(3).repeat_interleave(len(pixels))  # (3P,)
    pixels = pixels.repeat(3, 1)  # (3P, 2)
    rig = rig64.to(dtype=dtype)
    err, valid = round_trip_px(rig, view, pixels.to(dtype))
    assert valid.all()  # the fold lies beyond the corners of these cameras
    assert err.max() < 0.05  # the bound, float32 and float64
    if dtype == F64:
        assert err.max() < 1e-6


def test_rays_outputs() -> None:
    rig = monotonic_rig(3, seed=12)
    pixels = image_pixels(rig.sizes[0], steps=4, random=5)
    view = torch.arange(len(pixels)) % 3
    origins, directions = rig.rays(view, pixels)
    assert origins.shape == directions.shape == (len(pixels), 3)
    assert_close(origins, rig.centers[view])
    assert_close(directions.norm(dim=-1), torch.ones(len(pixels), dtype=F64))
    _, _, valid = rig.rays(view, pixels, return_valid=True)
    assert valid.dtype == torch.bool and valid.shape == (len(pixels),)


def test_rays_empty() -> None:
    origins, directions, valid = make_rig(2).rays(torch.zeros(0, dtype=torch.int64), torch.zeros(0, 2, dtype=F64),
                                                  return_valid=True)
    assert origins.shape == directions.shape == (0, 3) and valid.shape == (0,)


def test_rays_accept_other_integer_view_dtypes() -> None:
    rig = make_rig(2)
    pixels = torch.tensor([[100.0, 100.0], [200.0, 150.0]], dtype=F64)
    ref = rig.rays(torch.tensor([0, 1]), pixels)
    for dtype in (torch.int32, torch.uint8):
        out = rig.rays(torch.tensor([0, 1], dtype=dtype), pixels)
        assert torch.equal(out[0], ref[0]) and torch.equal(out[1], ref[1])


def test_rays_singular_jacobian_does_not_break_the_batch() -> None:
    # k1 = -2, k2 = 1: at normalised (1, 0) g = 1 + k1 + k2 = 0 and g' = k1 + 2 k2 = 0, so the Jacobian is 0
    # exactly, at Newton's starting point for the pixel (cx + fx, cy); it must not fail the other pixel.
    base = simple_rig()
    rig = CameraRig(base.K, torch.tensor([[-2.0, 1.0, 0, 0, 0]], dtype=F64), base.R, base.t, (480, 640))
    for dtype in (torch.float32, F64):
        pixels = torch.tensor([[820.0, 240.0], [330.0, 240.0]], dtype=dtype)
        err, valid = round_trip_px(rig.to(dtype=dtype), torch.zeros(2, dtype=torch.int64), pixels)
        assert valid.tolist() == [False, True] and err[1] < 1e-3


def test_rays_non_finite_pixels_are_invalid() -> None:
    _, _, valid = make_rig(1).rays(torch.zeros(2, dtype=torch.int64),
                                   torch.tensor([[float("nan"), 10.0], [10.0, 10.0]], dtype=F64), return_valid=True)
    assert valid.tolist() == [False, True]


# ---------------------------------------------------------------------------------------------------- the fold
@pytest.mark.parametrize("dtype", [torch.float32, F64], ids=["f32", "f64"])
def test_utrecht_fold_flags_pixels_beyond_it_and_valid_pixels_round_trip(dtype: torch.dtype) -> None:
    rig = utrecht_rig(dtype)
    H, W = UTRECHT_SIZE
    u, v = torch.meshgrid(torch.arange(-0.5, W, 4.0, dtype=F64), torch.arange(-0.5, H, 4.0, dtype=F64),
                          indexing="xy")
    span = torch.tensor([[-0.5, -0.5], [W - 0.5, -0.5], [-0.5, H - 0.5], [W - 0.5, H - 0.5]], dtype=F64)
    pixels = torch.cat([span, torch.stack([u.flatten(), v.flatten()], -1)])  # (P, 2)
    view = torch.zeros(len(pixels), dtype=torch.int64)
    err, valid = round_trip_px(rig, view, pixels.to(dtype))
    # Corners: the left ones are 335 px from cx, beyond the fold (0.813 normalised); the top right, 309 px, is not.
    assert valid[:4].tolist() == [False, True, False, False]
    assert err[valid].max() < 0.05  # every pixel flagged valid round-trips
    # The flags follow the radial fold (tangential terms are ~3e-4, hence the 0.5 % margins).
    _, reach = radial_fold(utrecht_rig())
    fx, fy, cx, cy = UTRECHT_K
    r_d = ((pixels - torch.tensor([cx, cy], dtype=F64)) / torch.tensor([fx, fy], dtype=F64)).norm(dim=-1)
    assert valid[r_d < 0.995 * reach].all()
    assert not valid[r_d > 1.005 * reach].any()
    assert 0 < (~valid).sum() < 0.05 * len(pixels)  # only the corner regions fold


def test_utrecht_rays_beyond_fold_point_at_the_nearest_reachable_pixel() -> None:
    """Pixels beyond the fold get the ray at the fold radius in the pixel's own direction (the docstring's promise)."""
    rig = utrecht_rig()
    H, W = UTRECHT_SIZE
    pixels = torch.tensor([[-0.5, -0.5], [-0.5, H - 0.5], [W - 0.5, H - 0.5], [0, 0], [2, H - 3]], dtype=F64)
    view = torch.zeros(len(pixels), dtype=torch.int64)
    err, valid = round_trip_px(rig, view, pixels)
    assert not valid.any()
    r_fold, reach = radial_fold(rig)
    fx, fy, cx, cy = UTRECHT_K
    c, f = torch.tensor([cx, cy], dtype=F64), torch.tensor([fx, fy], dtype=F64)
    gap_px = (((pixels - c) / f).norm(dim=-1) - reach) * fx  # distance to the reachable disc, about 0.5 to 4 px
    assert (err <= 1.2 * gap_px + 0.5).all()
    xy = rig.undistort(view, pixels)
    assert_close(xy.norm(dim=-1), r_fold.expand(len(pixels)) * (1 - 1e-6), rtol=1e-4, atol=1e-4)
    direction = torch.nn.functional.cosine_similarity(xy, (pixels - c) / f, dim=-1)
    assert (direction > 0.999).all()


def test_rig_valid_radius() -> None:
    assert torch.isinf(simple_rig().valid_radius).all()  # no distortion never folds
    r_fold, reach = radial_fold(utrecht_rig())
    assert 1.15 < r_fold.item() < 1.25  # d/dr [r (1 + k1 r^2 + k2 r^4 + k3 r^6)] = 0 at r ~ 1.208 for Utrecht
    assert 0.80 < reach.item() < 0.82  # so the left corners (0.82 normalised) are beyond the fold


# ---------------------------------------------------------------------------------------------------- undistort
def test_undistort_matches_cv2_inside_the_fold() -> None:
    rig = utrecht_rig()
    pixels = image_pixels(UTRECHT_SIZE, steps=25, random=200)
    view = torch.zeros(len(pixels), dtype=torch.int64)
    _, _, valid = rig.rays(view, pixels, return_valid=True)
    pixels, view = pixels[valid], view[valid]
    ours = rig.undistort(view, pixels)
    cv = cv2_undistort(rig, 0, pixels, CV2_CONVERGED)
    cv_err = reprojection_px(rig, view, cv, pixels)
    assert reprojection_px(rig, view, ours, pixels).max() < 1e-8
    converged = cv_err < 1e-8  # all but the pixels nearest the fold, where the fixed point crawls
    assert converged.float().mean() > 0.95
    assert (ours[converged] - cv[converged]).abs().max() < 1e-9  # normalised units (~5e-7 px)


def test_undistort_matches_cv2_mild_distortion() -> None:
    rig = make_rig(2, seed=5, distortion=0.3)
    pixels = image_pixels(rig.sizes[0], steps=9, random=20)
    for v in range(2):
        view = torch.full((len(pixels),), v, dtype=torch.int64)
        assert (rig.undistort(view, pixels) - cv2_undistort(rig, v, pixels, CV2_CONVERGED)).abs().max() < 1e-9


def test_kornia_fixed_point_is_off_near_the_fold_and_ours_is_right() -> None:
    """kornia #4285: the fixed-point undistortion (kornia's, and cv2's by default) is off near the fold.

    Inside the fold, near it, 5 fixed-point steps (the default of both) leave about 1 px of error at Utrecht's
    top-right corner; they converge with more steps. Beyond the fold the iteration cycles (its answer depends on
    the parity of num_iters); there ours flags the pixel and returns the nearest reachable ray.
    """
    rig = utrecht_rig()
    H, W = UTRECHT_SIZE
    eye = torch.eye(3, dtype=F64)
    inside = torch.tensor([[W - 0.5, -0.5], [W - 0.5, H / 2], [W / 2, H - 0.5]], dtype=F64)  # inside the fold
    view = torch.zeros(3, dtype=torch.int64)
    ours = rig.undistort(view, inside)
    kornia5 = undistort_points(inside, rig.K[0], rig.dist[0], new_K=eye)  # default num_iters=5
    cv_default = cv2_undistort(rig, 0, inside)
    cv_converged = cv2_undistort(rig, 0, inside, CV2_CONVERGED)
    err_kornia = reprojection_px(rig, view, kornia5, inside)
    assert err_kornia[0] > 0.5  # measured 1.01 px at the top-right corner; our tolerance is 0.05 px
    assert (err_kornia > 0.05).any()
    assert (kornia5 - cv_default).abs().max() < 1e-6  # cv2's default is the same 5 fixed-point steps
    assert reprojection_px(rig, view, ours, inside).max() < 1e-8
    assert (ours - cv_converged).abs().max() < 1e-9
    assert (ours - kornia5).abs().max() > 1e-3  # ~2e-3 normalised = ~1 px
    kornia50 = undistort_points(inside, rig.K[0], rig.dist[0], new_K=eye, num_iters=50)
    assert reprojection_px(rig, view, kornia50, inside).max() < 1e-6  # what is true: inside, it converges slowly

    beyond = torch.tensor([[-0.5, -0.5]], dtype=F64)  # top-left corner: beyond the fold
    k20, k21 = (undistort_points(beyond, rig.K[0], rig.dist[0], new_K=eye, num_iters=n) for n in (20, 21))
    e20, e21 = (reprojection_px(rig, view[:1], k, beyond) for k in (k20, k21))
    ours_err, ours_valid = round_trip_px(rig, view[:1], beyond)
    assert not ours_valid.any()
    assert (k20 - k21).abs().max() > 0.05  # a cycle, not a limit: the answer depends on the parity of num_iters
    assert min(e20.item(), e21.item()) > 10 * ours_err.item()  # measured 41644 px and 416 px vs ours ~4 px


# ---------------------------------------------------------------------------------------------------- conventions
def test_convention_world_to_camera_is_R_x_plus_t() -> None:
    rig = make_rig(2, seed=6, distortion=0.0)
    points = ball_points(20)
    pixels, depth, _ = rig.project(points)
    for v in range(2):
        x_cam = points @ rig.R[v].T + rig.t[v]  # x_cam = R x + t, row by row
        K = rig.K[v]
        expected = torch.stack([K[0, 0] * x_cam[:, 0] / x_cam[:, 2] + K[0, 2],
                                K[1, 1] * x_cam[:, 1] / x_cam[:, 2] + K[1, 2]], -1)
        assert_close(pixels[v], expected)
        assert_close(depth[v], x_cam[:, 2])


def test_convention_optical_axis_projects_to_principal_point() -> None:
    rig = make_rig(3, seed=8)  # with distortion: it is zero on the axis
    axis_world = rig.R[:, 2]  # (V, 3) R^T e_z
    points = rig.centers + 2.5 * axis_world  # (V, 3) one point on each camera's axis
    pixels, depth, valid = rig.project(points)
    own = pixels[torch.arange(3), torch.arange(3)]  # (V, 2)
    assert_close(own, rig.K[:, :2, 2])
    assert_close(depth[torch.arange(3), torch.arange(3)], torch.full((3,), 2.5, dtype=F64))
    origins, directions = rig.rays(torch.arange(3), rig.K[:, :2, 2].contiguous())
    assert_close(directions, axis_world)


def test_convention_x_right_y_down() -> None:
    k1, k2, _, _, k3 = UTRECHT_DIST
    rig = simple_rig(dist=(k1, k2, 0.0, 0.0, k3))  # radial only: the axes stay the axes
    pixels = rig.project(torch.tensor([[0.1, 0, 1], [0, 0.1, 1], [-0.1, -0.1, 1]], dtype=F64))[0][0]
    assert pixels[0, 0] > 320 and pixels[0, 1] == pytest.approx(240)  # +x right
    assert pixels[1, 1] > 240 and pixels[1, 0] == pytest.approx(320)  # +y down
    assert pixels[2, 0] < 320 and pixels[2, 1] < 240
    _, d = rig.rays(torch.zeros(2, dtype=torch.int64), torch.tensor([[400.0, 240], [320, 300]], dtype=F64))
    assert d[0, 0] > 0 and d[0, 1] == pytest.approx(0, abs=1e-12) and d[1, 1] > 0


def test_convention_pixel_centres_at_integers() -> None:
    rig = simple_rig(size=(48, 64))
    H, W = 48, 64
    eps = 1e-6
    pixels = torch.tensor([[[-0.5, -0.5], [W - 0.5, H - 0.5], [0, 0], [W - 1, H - 1],  # the extent, inclusive
                             [-0.5 - eps, 10], [W - 0.5 + eps, 10], [10, -0.5 - eps], [10, H - 0.5 + eps]]],
                          dtype=F64)
    assert rig.inside(pixels).tolist() == [[True] * 4 + [False] * 4]
    # a point on a ray through pixel (u, v) = (3, 4) lands on that integer pixel centre: K has no half-pixel shift
    point = torch.tensor([[(3 - 320) / 500, (4 - 240) / 500, 1.0]], dtype=F64)
    assert_close(rig.project(point)[0][0, 0], torch.tensor([3.0, 4.0], dtype=F64))


def test_convention_points_behind_camera_are_never_valid() -> None:
    rig = simple_rig(dist=UTRECHT_DIST)
    # mirror images of points that would project to the principal point and nearby: z < 0, z = 0, z tiny
    points = torch.tensor([[0, 0, -1], [0.1, 0.1, -2], [0, 0, 0], [0, 0, 1e-9], [0.01, 0, -1e-3], [0, 0, 1]],
                          dtype=F64)
    _, depth, valid = rig.project(points)
    assert valid.tolist() == [[False] * 5 + [True]]
    assert (depth[0, :3] <= 0).all()
    rig_many = make_rig(3, seed=9)  # behind every camera: reflect front points through each camera centre
    front = ball_points(100)
    _, _, valid_front = rig_many.project(front)
    for v in range(3):
        behind = 2 * rig_many.centers[v] - front  # (N, 3)
        assert not rig_many.project(behind)[2][v].any()
    assert valid_front.any()


def test_convention_pixels_outside_image_are_never_valid() -> None:
    rig = simple_rig(size=(480, 640))
    # normalised offsets that land just outside each border (left, right, top, bottom) and one inside
    px = torch.tensor([[-0.6, 240], [639.6, 240], [320, -0.6], [320, 479.6], [320, 240]], dtype=F64)
    points = torch.cat([(px - torch.tensor([320.0, 240])) / 500, torch.ones(5, 1, dtype=F64)], -1)
    assert rig.project(points * 3)[2].tolist() == [[False, False, False, False, True]]
    rig_many = make_rig(3, seed=10)
    pixels, _, valid = rig_many.project(ball_points(3000, radius=3.0))  # many project off the image
    H, W = rig_many.sizes[0]
    u, v = pixels[..., 0], pixels[..., 1]
    outside = (u < -0.5) | (u > W - 0.5) | (v < -0.5) | (v > H - 0.5)
    assert outside.any() and not valid[outside].any()


def test_convention_each_camera_uses_its_own_image_size() -> None:
    rig = simple_rig(2)
    rig = CameraRig(rig.K, rig.dist, rig.R, rig.t, torch.tensor([[100, 200], [300, 400]]))
    assert rig.sizes == ((100, 200), (300, 400)) and rig.max_image_size == (300, 400)
    point = torch.tensor([[(250 - 320) / 500, (50 - 240) / 500, 1.0]], dtype=F64)
    pixels, _, valid = rig.project(point)  # (u, v) = (250, 50) in both cameras
    assert_close(pixels[:, 0], torch.tensor([[250.0, 50.0]] * 2, dtype=F64))
    assert valid[:, 0].tolist() == [False, True]  # u = 250 is past camera 0's width of 200
    assert rig.inside(pixels).tolist() == [[False], [True]]


def test_convention_points_beyond_the_fold_are_invalid() -> None:
    rig = utrecht_rig()
    r_fold, _ = radial_fold(rig)
    # r = 1.5 (56 degrees off axis) is beyond the fold at ~1.21: the polynomial maps it back to ~0.58 normalised,
    # about 285 px right of cx, inside the 644 px wide image, where no real point could appear.
    r = torch.tensor([0.5, 0.6, 1.5], dtype=F64)
    points = torch.stack([r, torch.zeros(3, dtype=F64), torch.ones(3, dtype=F64)], -1)
    pixels, depth, valid = rig.project(points)
    assert 1.5 > r_fold.item()
    assert rig.inside(pixels).all() and (depth > 0).all()
    assert valid.tolist() == [[True, True, False]]


# ---------------------------------------------------------------------------------------------------- rig API
def test_centers() -> None:
    rig = make_rig(4, seed=13)
    expected = torch.stack([-rig.R[v].T @ rig.t[v] for v in range(4)])
    assert_close(rig.centers, expected)
    x_cam = torch.einsum("vij,vj->vi", rig.R, rig.centers) + rig.t  # each centre is its camera's origin
    assert_close(x_cam, torch.zeros(4, 3, dtype=F64), atol=1e-12, rtol=0)


def test_to_device_and_dtype(device: torch.device, dtype: torch.dtype) -> None:
    rig = make_rig(3, seed=14)
    moved = rig.to(device, dtype)
    for name in ("K", "dist", "R", "t"):
        value = getattr(moved, name)
        assert value.device.type == device.type and value.dtype == dtype
    assert moved.image_size.dtype == torch.int64 and moved.image_size.device.type == device.type
    assert moved.names == rig.names and moved.sizes == rig.sizes
    assert moved.device.type == device.type and moved.dtype == dtype
    points = ball_points(100)
    pixels, depth, valid = moved.project(points.to(device, dtype))
    ref_pixels, ref_depth, _ = rig.project(points)
    tol = 1e-9 if dtype == F64 else 5e-3
    assert_close(pixels.cpu().double(), ref_pixels, atol=tol, rtol=0)
    assert_close(depth.cpu().double(), ref_depth, atol=tol, rtol=0)
    assert valid.device.type == device.type
    assert torch.equal(rig.to().K, rig.K) and rig.to().names == rig.names  # None, None: unchanged
    assert rig.to(dtype=torch.float32).device == rig.device


def test_select() -> None:
    rig = make_rig(4, seed=15)
    sub = rig.select([2, 0])
    assert sub.names == ("c2", "c0") and sub.num_views == 2 and len(sub) == 2
    points = ball_points(30)
    full, sub_px = rig.project(points)[0], sub.project(points)[0]
    # Equal up to rounding: the (V, 3, 3) x points einsum blocks differently for 2 and 4 views (1e-16 m apart).
    assert_close(sub_px, full[[2, 0]], atol=1e-9, rtol=0)
    assert torch.equal(rig.select(torch.tensor([3])).K, rig.K[3:])


def test_state_dict_round_trip(tmp_path: Path) -> None:
    rig = make_rig(3, seed=16)
    rig = CameraRig(rig.K, rig.dist, rig.R, rig.t, torch.tensor([[480, 640], [240, 320], [480, 640]]),
                    ("front", "side é", "cam_10"))
    back = CameraRig.from_state_dict(rig.state_dict())
    path = tmp_path / "rig.safetensors"
    save_file(rig.state_dict(), str(path))
    loaded = CameraRig.from_state_dict(load_file(str(path)))
    for other in (back, loaded):
        assert other.names == rig.names and other.sizes == rig.sizes
        for name in ("K", "dist", "R", "t", "image_size"):
            assert torch.equal(getattr(other, name), getattr(rig, name))


def test_from_state_dict_missing_key() -> None:
    state = make_rig(1).state_dict()
    del state["R"]
    with pytest.raises(ValueError, match=r"state: missing camera keys \['R'\]"):
        CameraRig.from_state_dict(state)


def test_from_arrays() -> None:
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    rig = CameraRig.from_arrays(np.stack([K, K]), [[0.1, 0.01, 0, 0], [0.1, 0.01, 0, 0, 0.001]],
                                np.stack([np.eye(3)] * 2),
                                [[0, 0, 1], [0, 0, 2]], (480, 640), ["a", "b"])
    assert rig.dtype == F64 and rig.dist.shape == (2, 5) and rig.dist[0, 4] == 0  # ragged dist padded with k3 = 0
    assert rig.names == ("a", "b") and rig.sizes == ((480, 640), (480, 640))
    assert CameraRig.from_arrays(K[None], [[0.0] * 4], np.eye(3)[None], [[0, 0, 0]], (1, 1),
                                 dtype=torch.float32).dtype \
        == torch.float32


def test_dist_of_four_is_padded() -> None:
    base = simple_rig()
    rig = CameraRig(base.K, torch.tensor([[0.1, 0.01, 1e-3, 1e-3]], dtype=F64), base.R, base.t, (480, 640))
    assert rig.dist.shape == (1, 5) and rig.dist[0, 4] == 0


def test_default_names_and_repr() -> None:
    rig = simple_rig(2)
    assert rig.names == ("cam0", "cam1")
    assert "V=2" in repr(rig)


def test_look_at() -> None:
    eye = torch.tensor([[4.0, 0, 1.5], [0, -3, 2], [-2, 2, 0.5]], dtype=F64)
    target = torch.tensor([[0.0, 0, 1], [0.5, 0, 1], [0, 0, 0.8]], dtype=F64)
    up = torch.tensor([0.0, 0, 1], dtype=F64)
    R, t = look_at(eye, target, up)
    assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=F64).expand(3, 3, 3), atol=1e-12, rtol=0)
    assert_close(torch.linalg.det(R), torch.ones(3, dtype=F64))
    base = make_rig(3, seed=17)
    rig = CameraRig(base.K, base.dist, R, t, torch.tensor([480, 640]))
    assert_close(rig.centers, eye)
    pixels, _, valid = rig.project(target)
    own = pixels[torch.arange(3), torch.arange(3)]  # (V, 2) each camera's own target
    assert_close(own, rig.K[:, :2, 2])  # the target is on the optical axis: the principal point
    assert valid[torch.arange(3), torch.arange(3)].all()
    above = rig.project(target + 0.1 * up)[0][torch.arange(3), torch.arange(3)]
    assert (above[:, 1] < own[:, 1]).all()  # world up is image up (rows run against it)


# ---------------------------------------------------------------------------------------------------- errors
def _fields(rig: CameraRig) -> dict[str, object]:
    return {"K": rig.K, "dist": rig.dist, "R": rig.R, "t": rig.t, "image_size": rig.image_size, "names": rig.names}


def _with(**changes: object) -> dict[str, object]:
    fields = _fields(make_rig(2, seed=18))
    fields.update(changes)
    return fields


_RIG = make_rig(2, seed=18)
_FLIP = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64))


@pytest.mark.parametrize(("error", "match", "changes"), [
    (TypeError, "K", lambda: _with(K=_RIG.K.numpy())),
    (ValueError, "K", lambda: _with(K=_RIG.K[:, :, :2])),
    (ValueError, "dist", lambda: _with(dist=_RIG.dist[:, 0])),
    (ValueError, "dist", lambda: _with(dist=torch.cat([_RIG.dist, _RIG.dist[:1]]))),  # V mismatch
    (ValueError, "R", lambda: _with(R=_RIG.R[:, :2])),
    (ValueError, "t", lambda: _with(t=_RIG.t[:, :2])),
    (ValueError, "t", lambda: _with(t=_RIG.t[:1])),
    (TypeError, "K", lambda: _with(K=_RIG.K.long())),
    (TypeError, "dist", lambda: _with(dist=_RIG.dist.long())),
    (TypeError, "R", lambda: _with(R=_RIG.R.float())),
    (TypeError, "t", lambda: _with(t=_RIG.t.float())),
    (ValueError, "dist", lambda: _with(dist=_RIG.dist.to("meta"))),  # meta stands in for another device
    (ValueError, "R", lambda: _with(R=_RIG.R.to("meta"))),
    (ValueError, "t", lambda: _with(t=_RIG.t.to("meta"))),
    (ValueError, "K", lambda: _with(K=_RIG.K.clone().index_put_((torch.tensor([0]),), torch.tensor(float("nan"),
                                                                                              dtype=F64)))),
    (ValueError, "dist", lambda: _with(dist=_RIG.dist.clone().fill_(float("inf")))),
    (ValueError, "R", lambda: _with(R=_RIG.R.clone().fill_(float("nan")))),
    (ValueError, "t", lambda: _with(t=_RIG.t.clone().fill_(float("-inf")))),
    (ValueError, "positive focal", lambda: _with(K=_RIG.K * torch.tensor([0.0, 1, 1], dtype=F64)[:, None])),
    (ValueError, "positive focal", lambda: _with(K=_RIG.K * torch.tensor([1.0, -1, 1], dtype=F64)[:, None])),
    (ValueError, "R", lambda: _with(R=_RIG.R * 1.01)),  # not orthogonal
    (ValueError, "R", lambda: _with(R=_RIG.R @ _FLIP)),  # det -1: a reflection
    (ValueError, "R", lambda: _with(R=_RIG.R + 1e-2 * torch.randn(2, 3, 3, dtype=F64,
                                                                generator=torch.Generator().manual_seed(0)))),
    (ValueError, "dist", lambda: _with(dist=torch.zeros(2, 6, dtype=F64))),
    (ValueError, "dist", lambda: _with(dist=torch.zeros(2, 14, dtype=F64))),  # sensor tilt: unsupported
    (ValueError, "dist", lambda: _with(dist=torch.zeros(2, 3, dtype=F64))),
    (ValueError, "image_size", lambda: _with(image_size=torch.tensor([480, 640, 3]))),
    (ValueError, "image_size", lambda: _with(image_size=torch.tensor([[480, 640]] * 3))),
    (ValueError, "image_size", lambda: _with(image_size=torch.tensor([0, 640]))),
    (ValueError, "image_size", lambda: _with(image_size=torch.tensor([[480, 640], [480, -1]]))),
    (ValueError, "image_size", lambda: _with(image_size=torch.tensor([480.5, 640.0]))),
    (ValueError, "image_size", lambda: _with(image_size=(480.5, 640))),
    (ValueError, "names", lambda: _with(names=("a", "a"))),
    (ValueError, "names", lambda: _with(names=("a", "b", "c"))),
    (TypeError, "names", lambda: _with(names="ab")),
    (ValueError, "at least one camera", lambda: {"K": torch.zeros(0, 3, 3, dtype=F64),
                                                 "dist": torch.zeros(0, 5, dtype=F64),
                                                 "R": torch.zeros(0, 3, 3, dtype=F64),
                                                 "t": torch.zeros(0, 3, dtype=F64), "image_size": (480, 640)}),
])
def test_rig_validation(error: type[Exception], match: str, changes: Callable[[], dict[str, object]]) -> None:
    with pytest.raises(error, match=match):
        CameraRig(**changes())


@pytest.mark.parametrize(("error", "match", "points"), [
    (TypeError, "points", lambda: np.zeros((4, 3))),
    (ValueError, "points", lambda: torch.zeros(4, 2, dtype=F64)),
    (ValueError, "points", lambda: torch.zeros(3, dtype=F64)),
    (TypeError, "points", lambda: torch.zeros(4, 3, dtype=torch.float32)),  # rig is float64
    (TypeError, "points", lambda: torch.zeros(4, 3, dtype=torch.int64)),
    (ValueError, "points", lambda: torch.zeros(4, 3, dtype=F64, device="meta")),
])
def test_project_validation(error: type[Exception], match: str, points: Callable[[], object]) -> None:
    with pytest.raises(error, match=match):
        _RIG.project(points())


_PIX = torch.tensor([[10.0, 20.0], [30.0, 40.0]], dtype=F64)
_VIEW = torch.tensor([0, 1])


@pytest.mark.parametrize("method", ["rays", "undistort"])
@pytest.mark.parametrize(("error", "match", "view", "pixels"), [
    (TypeError, "view", lambda: [0, 1], lambda: _PIX),
    (TypeError, "pixels", lambda: _VIEW, lambda: _PIX.numpy()),
    (ValueError, "view", lambda: _VIEW[:, None], lambda: _PIX),
    (ValueError, "pixels", lambda: _VIEW, lambda: _PIX[:, :1]),
    (ValueError, "pixels", lambda: _VIEW, lambda: _PIX[:1]),  # N mismatch
    (TypeError, "view", lambda: _VIEW.double(), lambda: _PIX),
    (TypeError, "view", lambda: _VIEW.bool(), lambda: _PIX),
    (TypeError, "pixels", lambda: _VIEW, lambda: _PIX.long()),  # int pixels
    (TypeError, "pixels", lambda: _VIEW, lambda: _PIX.float()),  # rig is float64
    (ValueError, "pixels", lambda: _VIEW, lambda: _PIX.to("meta")),
    (ValueError, "view", lambda: _VIEW.to("meta"), lambda: _PIX),
    (ValueError, "view", lambda: torch.tensor([0, 2]), lambda: _PIX),  # V = 2
    (ValueError, "view", lambda: torch.tensor([-1, 0]), lambda: _PIX),
])
def test_rays_and_undistort_validation(method: str, error: type[Exception], match: str, view: Callable[[], object],
                                       pixels: Callable[[], object]) -> None:
    with pytest.raises(error, match=match):
        getattr(_RIG, method)(view(), pixels())


def test_inside_validation() -> None:
    with pytest.raises(ValueError, match="pixels"):
        _RIG.inside(torch.zeros(3, 5, 2, dtype=F64))  # V = 2
    with pytest.raises(TypeError, match="pixels"):
        _RIG.inside(np.zeros((2, 5, 2)))


# ---------------------------------------------------------------------------------------------------- properties
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), fx=st.floats(640.0, 900.0), u=st.floats(0.0, 1.0), v=st.floats(0.0, 1.0),
       distortion=st.floats(0.0, 1.0))
def test_property_rays_round_trip_random_cameras(seed: int, fx: float, u: float, v: float, distortion: float) -> None:
    rig = make_rig(2, seed=seed, fx=(fx, fx), distortion=distortion)
    H, W = rig.sizes[0]
    pixel = torch.tensor([[u * W - 0.5, v * H - 0.5]] * 2, dtype=F64)
    view = torch.tensor([0, 1])
    err, valid = round_trip_px(rig, view, pixel, seed=seed)
    assert valid.all() and err.max() < 1e-6
    # and project agrees with cv2 at a point along the ray
    origins, directions = rig.rays(view, pixel)
    point = origins[:1] + 2.0 * directions[:1]
    assert (rig.project(point)[0] - cv2_project(rig, point)).abs().max() < 1e-8


def test_from_arrays_rejects_distortion_vectors_it_would_misread() -> None:
    # Found in review: [k1, k2, k3] was padded to [k1, k2, k3, 0, 0], reading k3 as p1.
    K = [[[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]]
    with pytest.raises(ValueError, match="dist"):
        CameraRig.from_arrays(K, [[0.1, 0.2, 0.3]], [torch.eye(3).tolist()], [[0.0, 0, 2]], [[480, 640]])
    rig = CameraRig.from_arrays(K, [[0.1, 0.2, 0.0, 0.0]], [torch.eye(3).tolist()], [[0.0, 0, 2]], [[480, 640]])
    assert rig.dist.shape == (1, 5)


def test_review_findings_rig_types_and_degenerate_look_at() -> None:
    K = torch.tensor([[[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]], dtype=torch.float64)
    args = (K, torch.zeros(1, 5, dtype=torch.float64), torch.eye(3, dtype=torch.float64)[None],
            torch.tensor([[0.0, 0, 2]], dtype=torch.float64))
    rig = CameraRig(*args, torch.tensor([[480, 640]]))
    with pytest.raises(TypeError, match="float32 or float64"):  # had raised NotImplementedError lu_cpu
        rig.to(dtype=torch.float16)
    for size in (None, "480"):
        with pytest.raises(TypeError, match="image_size"):
            CameraRig(*args, size)
    eye = torch.tensor([[0.0, 0.0, 2.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="eye"):  # had returned an all-zero R
        look_at(eye, eye, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="up"):
        look_at(eye, torch.zeros(1, 3, dtype=torch.float64), torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))


def test_project_non_finite_points_are_invalid_with_finite_pixels() -> None:
    # Found in review: a point at infinite depth gave NaN pixels.
    rig = make_rig(2)
    pts = torch.tensor([[0.0, 0.0, math.inf], [math.nan, 0.0, 1.0], [1e300, 0.0, 2.0], [0.0, 0.0, 1.0]], dtype=F64)
    pixels, _, valid = rig.project(pts)
    assert torch.isfinite(pixels).all() and not valid[:, :3].any()
    pixels, _, valid = rig.to(dtype=torch.float32).project(torch.tensor([[1e30, 0.0, 2.0], [1e20, 0.0, 1e-3]]))
    assert torch.isfinite(pixels).all() and not valid.any()


@pytest.mark.parametrize("k1", [0.0, -0.3, -0.45])  # no fold (valid radius inf), mild barrel, a fold at r 0.86
def test_rays_gradients_are_finite_and_match_finite_differences(k1: float) -> None:
    # Found in review: NaN everywhere for a lens that never folds (0 * inf in the unused fold branch), and at
    # the principal point (hypot at the origin).
    K = torch.tensor([[[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]], dtype=F64)
    rig = CameraRig(K, torch.tensor([[k1, 0.1 if k1 == -0.3 else 0.0, 0, 0, 0]], dtype=F64),
                    torch.eye(3, dtype=F64)[None], torch.zeros(1, 3, dtype=F64), (480, 640))
    px = torch.tensor([[100.0, 50.0], [320.0, 240.0], [0.0, 0.0]], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p: rig.rays(torch.zeros(3, dtype=torch.int64), p)[1], (px,),
                                    eps=1e-6, atol=1e-5)
