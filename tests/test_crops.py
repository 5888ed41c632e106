"""Multi-view crops: batched sampling equals a per-point, per-view numpy loop with cv2.projectPoints."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from limbtorch.cameras import CameraRig, look_at
from limbtorch.crops import crop_vectors, crop_views, extract_crops, to_float_images


def _rig(views: int = 3, size: tuple[int, int] = (60, 80)) -> CameraRig:
    ang = torch.arange(views, dtype=torch.float64) * 2 * torch.pi / views
    eye = torch.stack([3 * ang.cos(), 3 * ang.sin(), torch.full_like(ang, 1.5)], -1)
    R, t = look_at(eye, torch.zeros(views, 3, dtype=torch.float64), torch.tensor([0, 0, 1.0], dtype=torch.float64))
    K = torch.tensor([[70.0, 0, 39.5], [0, 72.0, 29.5], [0, 0, 1]], dtype=torch.float64).expand(views, 3, 3)
    dist = torch.tensor([-0.1, 0.02, 1e-3, -1e-3, 0.0], dtype=torch.float64).expand(views, 5)
    return CameraRig(K.clone(), dist.clone(), R, t, size)


def _bilinear_border(img: np.ndarray, u: float, v: float) -> np.ndarray:
    """Bilinear sample of (C, H, W) at pixel (u, v) with pixel centres at integers, clamped at the border."""
    _, h, w = img.shape
    u, v = min(max(u, 0.0), w - 1.0), min(max(v, 0.0), h - 1.0)
    u0, v0 = int(np.floor(u)), int(np.floor(v))
    u1, v1 = min(u0 + 1, w - 1), min(v0 + 1, h - 1)
    a, b = u - u0, v - v0
    return ((1 - a) * (1 - b) * img[:, v0, u0] + a * (1 - b) * img[:, v0, u1]
            + (1 - a) * b * img[:, v1, u0] + a * b * img[:, v1, u1])


def _reference_crop(img: np.ndarray, rig: CameraRig, view: int, point: np.ndarray, extent, size,
                    angle_deg: float = 0.0) -> np.ndarray:
    """One view's crop of one point, normalised to [0, 1], by loops (the house's naive reference)."""
    out = _reference_samples(img, rig, view, point, extent, size, angle_deg)
    lo, hi = out.min(), out.max()
    return (out - lo) / (hi - lo) if hi - lo > 1e-6 else np.zeros_like(out)


def _reference_samples(img: np.ndarray, rig: CameraRig, view: int, point: np.ndarray, extent, size,
                       angle_deg: float = 0.0) -> np.ndarray:
    """One view's (C, h, w) samples around one point, as sampled (cv2.projectPoints, bilinear loops); the lattice
    turned by ``angle_deg`` in pixels (x right, y down)."""
    R, t = rig.R[view].numpy(), rig.t[view].numpy()
    rvec, _ = cv2.Rodrigues(R)
    px, _ = cv2.projectPoints(point[None], rvec, t, rig.K[view].numpy(), rig.dist[view].numpy())
    u, v = px[0, 0]
    depth = (R @ point + t)[2]
    fx, fy = rig.K[view, 0, 0].item(), rig.K[view, 1, 1].item()
    h, w = size
    out = np.zeros((img.shape[0], h, w))
    for i in range(h):
        for j in range(w):
            du = ((j + 0.5) / w - 0.5) * extent[1] * fx / depth
            dv = ((i + 0.5) / h - 0.5) * extent[0] * fy / depth
            c, s = np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))
            out[:, i, j] = _bilinear_border(img, u + c * du - s * dv, v + s * du + c * dv)
    return out


def _random_scene(seed: int, frames: int, channels: int, points: int) -> tuple[CameraRig, torch.Tensor, torch.Tensor]:
    """``_rig()``, random float64 images (frames, 3 views, channels, 60, 80) and points (frames, points, 3) near the
    origin, metres."""
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(frames, 3, channels, 60, 80, generator=g, dtype=torch.float64)
    return _rig(), images, (torch.rand(frames, points, 3, generator=g, dtype=torch.float64) - 0.5) * 0.6


def test_batched_crops_match_per_point_loop():
    rig, images, points = _random_scene(0, frames=2, channels=3, points=5)
    extent, size = (0.3, 0.2), (6, 5)
    crops = extract_crops(images, rig, points, extent, size)
    assert crops.values.shape == (2, 5, 3, 3, 6, 5) and crops.valid.all()
    for b in range(2):
        for n in range(5):
            for v in range(3):
                ref = _reference_crop(images[b, v].numpy(), rig, v, points[b, n].numpy(), extent, size)
                np.testing.assert_allclose(crops.values[b, n, v].numpy(), ref, atol=1e-6)


def test_turned_crops_match_the_loop_turning_its_lattice_in_pixels():
    # fx != fy, a non-square extent and lattice: the turn is in pixels; 0 degrees is the unturned crop bit for bit
    rig, images, points = _random_scene(7, frames=1, channels=1, points=4)
    extent, size = (0.3, 0.2), (6, 5)
    plain, _ = crop_views(images, rig, points, extent, size)
    assert torch.equal(crop_views(images, rig, points, extent, size, angle_deg=0.0)[0], plain)
    for angle in (30.0, -75.0, 90):
        turned, valid = crop_views(images, rig, points, extent, size, angle_deg=angle)  # (V, B, N, h * w)
        assert valid.all()
        for n in range(4):
            for v in range(3):
                ref = _reference_crop(images[0, v].numpy(), rig, v, points[0, n].numpy(), extent, size, angle)
                np.testing.assert_allclose(turned[v, 0, n].numpy(), ref.reshape(-1), atol=1e-6)
    for bad in (float("nan"), "30", True):
        with pytest.raises(ValueError, match="angle_deg"):
            crop_views(images, rig, points, extent, size, angle_deg=bad)


def test_silhouette_channel_is_the_masks_crop_after_the_images_normalised_crop():
    g = torch.Generator().manual_seed(4)
    rig = _rig()
    images = torch.rand(2, 3, 3, 60, 80, generator=g, dtype=torch.float64)
    masks = torch.rand(2, 3, 60, 80, generator=g) > 0.5
    points = (torch.rand(2, 4, 3, generator=g, dtype=torch.float64) - 0.5) * 0.6
    extent, size = (0.3, 0.2), (6, 5)
    crops = extract_crops(images, rig, points, extent, size, silhouettes=masks)
    assert crops.values.shape == (2, 4, 3, 4, 6, 5)
    plain = extract_crops(images, rig, points, extent, size).values
    torch.testing.assert_close(crops.values[:, :, :, :3], plain)  # the image's channels normalised as before
    for b in range(2):
        for n in range(4):
            for v in range(3):
                ref = _reference_samples(masks[b, v, None].double().numpy(), rig, v, points[b, n].numpy(), extent,
                                         size)  # the mask as sampled, not normalised
                np.testing.assert_allclose(crops.values[b, n, v, 3:].numpy(), ref, atol=1e-6)
    assert crops.values[:, :, :, 3].min() >= 0 and crops.values[:, :, :, 3].max() <= 1
    vectors, _ = crop_vectors(images, rig, points, extent, size, chunk_points=3, silhouettes=masks)
    torch.testing.assert_close(vectors, crops.vectors())  # chunked, view-major: the same layout
    with pytest.raises(TypeError, match="silhouettes"):
        extract_crops(images, rig, points, extent, size, silhouettes=masks.float())
    with pytest.raises(ValueError, match="silhouettes"):
        extract_crops(images, rig, points, extent, size, silhouettes=masks[:, :2])


def test_crop_pixel_size_follows_depth():
    # Twice as far along the same ray, twice the metric extent covers exactly the same pixels.
    g = torch.Generator().manual_seed(3)
    rig = _rig(views=1, size=(60, 80))
    images = torch.rand(1, 1, 1, 60, 80, generator=g, dtype=torch.float64)
    centre = rig.centers[0]
    near = torch.tensor([0.05, 0.02, 0.1], dtype=torch.float64)
    far = centre + 2 * (near - centre)
    a = extract_crops(images, rig, near[None, None], (0.1, 0.15), (5, 5)).values
    b = extract_crops(images, rig, far[None, None], (0.2, 0.3), (5, 5)).values
    torch.testing.assert_close(a, b)


def test_outside_points_are_marked_and_finite():
    rig = _rig()
    images = torch.rand(1, 3, 3, 60, 80, dtype=torch.float64)
    points = torch.tensor([[[0.0, 0.0, 0.0], [50.0, 0.0, 0.0]]], dtype=torch.float64)
    crops = extract_crops(images, rig, points, (0.3, 0.3), (4, 4))
    assert crops.valid[0, 0].all() and not crops.valid[0, 1].all()
    assert torch.isfinite(crops.values).all()


def test_flat_crop_normalises_to_zero_and_range_is_unit():
    rig = _rig()
    flat = torch.full((1, 3, 1, 60, 80), 0.5, dtype=torch.float64)
    points = torch.zeros(1, 2, 3, dtype=torch.float64)
    assert (extract_crops(flat, rig, points, (0.3, 0.3), (4, 4)).values == 0).all()
    noisy = torch.rand(1, 3, 1, 60, 80, dtype=torch.float64)
    values = extract_crops(noisy, rig, points, (0.3, 0.3), (4, 4)).values
    assert (values.amin((-3, -2, -1)) == 0).all() and torch.allclose(values.amax((-3, -2, -1)),
                                                                        torch.ones((), dtype=values.dtype))


def test_chunked_vectors_equal_one_call():
    g = torch.Generator().manual_seed(1)
    rig = _rig()
    images = torch.rand(1, 3, 1, 60, 80, generator=g, dtype=torch.float64)
    points = (torch.rand(1, 11, 3, generator=g, dtype=torch.float64) - 0.5) * 0.5
    whole = extract_crops(images, rig, points, (0.2, 0.2), (3, 4)).vectors()
    chunked, valid = crop_vectors(images, rig, points, (0.2, 0.2), (3, 4), chunk_points=4)
    assert chunked.shape == (1, 11, 3 * 12) and valid.shape == (1, 11)
    torch.testing.assert_close(chunked, whole)


def test_grey_conversion_matches_opencv():
    g = torch.Generator().manual_seed(2)
    rgb = torch.randint(0, 256, (3, 10, 12), generator=g, dtype=torch.uint8)
    grey = to_float_images(rgb)[0]
    ref = cv2.cvtColor(np.ascontiguousarray(rgb.permute(1, 2, 0).numpy()), cv2.COLOR_RGB2GRAY) / 255.0
    np.testing.assert_allclose(grey.numpy(), ref, atol=1 / 255 + 1e-6)


def test_gradcheck_crops_wrt_images():
    rig = _rig(views=1, size=(12, 16))
    points = torch.tensor([[[0.05, -0.02, 0.1]]], dtype=torch.float64)
    images = torch.rand(1, 1, 1, 12, 16, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda im: extract_crops(im, rig, points, (0.2, 0.2), (3, 3)).values, (images,))


def test_bad_arguments():
    rig = _rig()
    images = torch.rand(1, 3, 1, 60, 80, dtype=torch.float64)
    points = torch.zeros(1, 2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="images"):
        extract_crops(images[:, :2], rig, points, (0.2, 0.2), (3, 3))
    with pytest.raises(ValueError, match="images"):
        extract_crops(images[..., :50], rig, points, (0.2, 0.2), (3, 3))
    with pytest.raises(ValueError, match="points"):
        extract_crops(images, rig, points[..., :2], (0.2, 0.2), (3, 3))
    with pytest.raises(ValueError, match="extent_m"):
        extract_crops(images, rig, points, (0.0, 0.2), (3, 3))
    with pytest.raises(ValueError, match="size_px"):
        extract_crops(images, rig, points, (0.2, 0.2), (1, 3))
    with pytest.raises(TypeError, match="images"):
        extract_crops(images.to(torch.uint8), rig, points, (0.2, 0.2), (3, 3))


def test_per_point_extents_equal_separate_calls():
    g = torch.Generator().manual_seed(4)
    rig = _rig()
    images = torch.rand(2, 3, 1, 60, 80, generator=g, dtype=torch.float64)
    points = (torch.rand(2, 4, 3, generator=g, dtype=torch.float64) - 0.5) * 0.4
    extents = torch.tensor([[0.1, 0.2], [0.3, 0.1], [0.2, 0.2], [0.15, 0.25]], dtype=torch.float64)
    joint = extract_crops(images, rig, points, extents, (4, 3)).values
    for n in range(4):
        alone = extract_crops(images, rig, points[:, n : n + 1], tuple(extents[n].tolist()), (4, 3)).values
        torch.testing.assert_close(joint[:, n : n + 1], alone)


def test_no_points_give_empty_crops():
    rig = _rig()
    images = torch.rand(1, 3, 1, 60, 80, dtype=torch.float64)
    crops = extract_crops(images, rig, torch.zeros(1, 0, 3, dtype=torch.float64), (0.2, 0.2), (3, 3))
    assert crops.values.shape == (1, 0, 3, 1, 3, 3) and crops.valid.shape == (1, 0, 3)
    vectors, valid = crop_vectors(images, rig, torch.zeros(1, 0, 3, dtype=torch.float64), (0.2, 0.2), (3, 3))
    assert vectors.shape == (1, 0, 27) and valid.shape == (1, 0)


def test_review_findings_empty_batches_and_argument_checks():
    rig = _rig()
    images = torch.rand(0, 3, 1, 60, 80)
    points = torch.zeros(0, 4, 3)
    crops = extract_crops(images, rig, points.double(), (0.2, 0.1), (6, 4))
    assert crops.values.shape == (0, 4, 3, 1, 6, 4) and crops.valid.shape == (0, 4, 3)
    vectors, valid = crop_vectors(images, rig, points.double(), (0.2, 0.1), (6, 4))
    assert vectors.shape == (0, 4, 3 * 6 * 4) and valid.shape == (0, 4)
    images, points = torch.rand(1, 3, 1, 60, 80), torch.zeros(1, 2, 3, dtype=torch.float64)
    for extent in ((0.1,), (0.1, 0.1, 0.1), (float("inf"), 0.1)):
        with pytest.raises(ValueError, match="extent_m"):  # had broadcast, failed, or given all-zero crops
            extract_crops(images, rig, points, extent, (6, 4))
    for size in ((5.9, 4.2), "54"):
        with pytest.raises(ValueError, match="size_px"):  # had been truncated to (5, 4)
            extract_crops(images, rig, points, (0.2, 0.1), size)
    with pytest.raises(ValueError, match="frames"):  # RGBA had come back with 4 channels, not grey
        to_float_images(torch.zeros(2, 4, 5, 5, dtype=torch.uint8))
    with pytest.raises(ValueError, match="frames"):
        to_float_images(torch.zeros(5, 5))
    with pytest.raises(TypeError, match="frames"):
        to_float_images(np.zeros((1, 3, 5, 5), np.uint8))
