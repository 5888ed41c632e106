"""Silhouettes: per-pixel EM background mixtures, the foreground rule, clean-up, state round trips."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from limbtorch.silhouette import BackgroundModel, remove_small_blobs
from tests import reference
from tests.conftest import assert_close


def make_background(frames: int = 12, views: int = 2, size: tuple[int, int] = (6, 8), seed: int = 0,
                    noise: float = 4.0, bimodal: bool = True) -> torch.Tensor:
    """(T, V, 3, H, W) uint8 frames of an empty scene: a random colour per pixel plus Gaussian noise; with
    ``bimodal`` a quarter of the pixels flicker between two colours (a waving leaf, a monitor)."""
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(1, views, 3, *size, generator=g) * 200 + 20
    other = torch.rand(1, views, 3, *size, generator=g) * 200 + 20
    flicker = (torch.rand(frames, 1, 1, *size, generator=g) < 0.4) & (torch.rand(1, 1, 1, *size, generator=g) < 0.25)
    colour = torch.where(flicker & bimodal, other, base)
    return (colour + noise * torch.randn(frames, views, 3, *size, generator=g)).round().clamp(0, 255).to(torch.uint8)


# ---------------------------------------------------------------------- fitting
def test_fit_shapes_and_dtypes() -> None:
    bg = make_background()
    model = BackgroundModel.fit(bg)
    assert model.means.shape == (2, 3, 3, 6, 8) and model.variances.shape == (2, 3, 3, 6, 8)
    assert model.weights.shape == (2, 3, 6, 8) and model.means.dtype == torch.float32
    assert_close(model.weights.sum(1), torch.ones(2, 6, 8))
    assert (model.variances >= model.var_floor * (1 - 1e-6)).all()
    assert (model.num_views, model.components, model.channels, model.image_size) == (2, 3, 3, (6, 8))
    assert BackgroundModel.fit(bg.double() / 255).means.dtype == torch.float64  # float frames keep their dtype


def test_fit_matches_per_pixel_loop_reference() -> None:
    bg = make_background(frames=30, views=2, size=(3, 4), seed=1, noise=2.0)  # 14 of 24 pixels get EM
    model = BackgroundModel.fit(bg, iters=30, tol=1e-4)
    x = bg.double() * (1 / 255)  # (T, V, 3, H, W) as fit scales them, so that frames of equal brightness tie alike
    kinds = set()
    for v, i, j in [(v, i, j) for v in range(2) for i in range(3) for j in range(4)]:  # every pixel
        means, var, weights = reference.fit_pixel(x[:, v, :, i, j], 3, 30, 1e-4, model.var_floor)
        kinds.add(bool((weights == 1 / 3).all()))
        assert_close(model.means[v, :, :, i, j], means, atol=1e-5, rtol=0)
        assert_close(model.variances[v, :, :, i, j], var, atol=1e-6, rtol=1e-4)
        assert_close(model.weights[v, :, i, j], weights, atol=1e-5, rtol=0)
    assert kinds == {True, False}  # both kinds of pixel: one Gaussian, and EM from the quantiles


def _em_pixel_of(bg: torch.Tensor, tol: float) -> tuple[int, int, int]:
    """(v, i, j) of the first pixel that gets EM (its brightness split beats one Gaussian), by the reference."""
    x = bg.double() / 255
    for v, i, j in [(v, i, j) for v in range(bg.shape[1]) for i in range(bg.shape[3]) for j in range(bg.shape[4])]:
        if reference.gaussian_or_split(x[:, v, :, i, j], 3, (2 / 255) ** 2, tol)[2]:
            return v, i, j
    raise AssertionError("no pixel gets EM")


@pytest.mark.parametrize("iters", [0, 1, 2])
def test_fit_iteration_cap_matches_reference(iters: int) -> None:
    bg = make_background(frames=9, views=1, size=(2, 3), seed=4)
    model = BackgroundModel.fit(bg, iters=iters, tol=0.0)
    v, i, j = _em_pixel_of(bg, 0.0)
    x = bg.double() / 255
    means, var, weights = reference.em_pixel(x[:, v, :, i, j], 3, iters, 0.0, model.var_floor)
    assert_close(model.means[v, :, :, i, j], means, atol=1e-5, rtol=0)
    assert_close(model.weights[v, :, i, j], weights, atol=1e-5, rtol=0)


def test_fit_does_not_depend_on_chunking_or_pixel_order() -> None:
    bg = make_background(frames=10, size=(5, 7), seed=2)
    a = BackgroundModel.fit(bg, chunk_pixels=1 << 14)
    b = BackgroundModel.fit(bg, chunk_pixels=3)
    perm = torch.randperm(7, generator=torch.Generator().manual_seed(0))
    c = BackgroundModel.fit(bg[..., perm])  # columns shuffled: each pixel's own fit is unchanged
    for name in ("means", "variances", "weights"):
        assert_close(getattr(a, name), getattr(b, name), atol=1e-6, rtol=1e-5)
        assert_close(getattr(a, name)[..., perm], getattr(c, name), atol=1e-6, rtol=1e-5)


def _em_everywhere(bg: torch.Tensor) -> BackgroundModel:
    """EM from the quantiles at every pixel, the naive reference in float64 (what fit did before it kept one
    Gaussian where the split is no more likely)."""
    x = bg.double() * (1 / 255)  # as fit scales them, so that frames of equal brightness tie alike
    n_views, height, width = bg.shape[1], bg.shape[3], bg.shape[4]
    fits = [reference.em_pixel(x[:, v, :, i, j], 3, 100, 1e-3, (2 / 255) ** 2)
            for v in range(n_views) for i in range(height) for j in range(width)]
    means, var, weights = (torch.stack([f[k] for f in fits]) for k in range(3))  # (V*H*W, G, ...)
    return BackgroundModel(means.view(n_views, height, width, 3, -1).permute(0, 3, 4, 1, 2),
                           var.view(n_views, height, width, 3, -1).permute(0, 3, 4, 1, 2),
                           weights.view(n_views, height, width, 3).permute(0, 3, 1, 2))


@pytest.mark.parametrize(("source", "train_mean", "train_min"), [("capture", -0.04, -0.3), ("flicker", -0.08, -0.5)])
def test_fit_log_likelihood_close_to_em_everywhere(source: str, train_mean: float, train_min: float) -> None:
    # 60 frames of the empty scene: fit on 40, the other 20 held out. "capture": the built-in room (sensor noise 2
    # levels); "flicker": make_background's random colours, noise 4, a quarter of the pixels flickering between two
    # colours (a split by brightness alone, blind to two hues of one brightness, gave a training mean of -0.13).
    if source == "capture":
        from limbtorch.synthetic import make_capture

        bg = make_capture(frames=1, views=2, size=(12, 16), seed=0, background_frames=60).background()
    else:
        bg = make_background(frames=60, views=2, size=(6, 8), seed=5)
    ours = BackgroundModel.fit(bg[:40], dtype=torch.float32)
    assert ((ours.weights == 1 / 3).all(1)).any()  # some pixels are one Gaussian
    ours, ref = ours.to(dtype=torch.float64), _em_everywhere(bg[:40])
    train = ours.log_likelihood(bg[:40]).mean(0) - ref.log_likelihood(bg[:40]).mean(0)  # (V, H, W) nats per frame
    held = ours.log_likelihood(bg[40:]).mean(0) - ref.log_likelihood(bg[40:]).mean(0)
    # Measured: on the training frames EM's extra components fit the noise (capture: mean -0.024, worst pixel -0.16;
    # flicker: -0.053 and -0.36; the bounds leave about 1.5x that); on the held-out frames one Gaussian is the
    # better fit on average (+0.014 and +0.043; single pixels vary either way, as EM's own fits of noise do).
    assert train.mean() >= train_mean and train.min() >= train_min, (train.mean(), train.min())
    assert held.mean() >= 0, held.mean()


def test_fit_on_the_frames_device(device: torch.device) -> None:
    bg = make_background(frames=30, size=(5, 7), seed=3, noise=2.0)
    here, there = BackgroundModel.fit(bg), BackgroundModel.fit(bg.to(device))
    assert there.means.device.type == device.type
    for name in ("means", "variances", "weights"):
        assert_close(getattr(there, name).cpu(), getattr(here, name), atol=1e-5, rtol=1e-4)


def test_fit_recovers_a_bimodal_pixel() -> None:
    # One pixel flickers between grey 50 and grey 200 (30 % at 200) with noise sigma 2: EM must find both modes.
    g = torch.Generator().manual_seed(3)
    high = torch.rand(200, generator=g) < 0.3
    values = torch.where(high, 200.0, 50.0) + 2.0 * torch.randn(200, generator=g)
    frames = values.round().clamp(0, 255).to(torch.uint8).reshape(200, 1, 1, 1, 1).expand(200, 1, 3, 1, 1)
    model = BackgroundModel.fit(frames.contiguous())
    means = model.means[0, :, 0, 0, 0] * 255  # (G,)
    weights = model.weights[0, :, 0, 0]
    near_high = (means - 200).abs() < 3
    near_low = (means - 50).abs() < 3
    assert near_high.any() and near_low.any()
    assert abs(float(weights[near_high].sum()) - float(high.float().mean())) < 0.02


def test_variance_floor_for_noise_free_pixels() -> None:
    frames = torch.full((8, 1, 3, 4, 4), 120, dtype=torch.uint8)  # a rendered, noise-free background
    model = BackgroundModel.fit(frames, var_floor=1e-4)
    assert torch.isfinite(model.variances).all() and (model.variances == torch.tensor(1e-4).float()).all()
    assert not model.foreground(frames[:1]).any()
    changed = frames[:1].clone()
    # log p = 3 * (-0.5 log(2 pi 1e-4)) - 3 d^2 / 2e-4 = 11.06 - 15000 d^2: foreground (log p <= 0) from
    # d = 0.0272, i.e. 7 grey levels off in every channel.
    changed[..., 1, 2] = 130  # 10 levels: log p = 11.06 - 23.1 < 0
    changed[..., 3, 3] = 123  # 3 levels: log p = 11.06 - 2.1 > 0
    fg = model.foreground(changed)
    assert fg[0, 0, 1, 2] and fg.sum() == 1


def test_random_init_is_reproducible() -> None:
    bg = make_background(frames=10, size=(3, 3))
    a = BackgroundModel.fit(bg, init="random", generator=torch.Generator().manual_seed(4))
    b = BackgroundModel.fit(bg, init="random", generator=torch.Generator().manual_seed(4))
    assert torch.equal(a.means, b.means) and torch.equal(a.variances, b.variances)


def test_grey_frames() -> None:
    bg = make_background(frames=10, size=(4, 5))[:, :, 0]  # (T, V, H, W)
    model = BackgroundModel.fit(bg)
    assert model.channels == 1 and model.means.shape == (2, 3, 1, 4, 5)
    assert model.foreground(bg[:3]).shape == (3, 2, 4, 5)


def test_fit_errors() -> None:
    bg = make_background(frames=4)
    with pytest.raises(ValueError, match="frames"):
        BackgroundModel.fit(bg[:2])  # fewer frames than components
    with pytest.raises(ValueError, match="frames"):
        BackgroundModel.fit(bg[:, 0, 0])  # (T, H, W)
    with pytest.raises(ValueError, match="frames"):
        BackgroundModel.fit(bg[:, :, :2])  # two channels
    with pytest.raises(ValueError, match="frames"):
        BackgroundModel.fit(bg.float())  # floats must be in [0, 1]
    with pytest.raises(TypeError, match="frames"):
        BackgroundModel.fit(bg.to(torch.int32))
    with pytest.raises(ValueError, match="components"):
        BackgroundModel.fit(bg, components=0)
    with pytest.raises(ValueError, match="var_floor"):
        BackgroundModel.fit(bg, var_floor=0.0)
    with pytest.raises(ValueError, match="chunk_pixels"):
        BackgroundModel.fit(bg, chunk_pixels=0)
    with pytest.raises(ValueError, match="init"):
        BackgroundModel.fit(bg, init="kmeans")
    with pytest.raises(ValueError, match="iters"):
        BackgroundModel.fit(bg, iters=-1)
    with pytest.raises(TypeError, match="dtype"):
        BackgroundModel.fit(bg, dtype=torch.int64)
    nan = bg.float() / 255
    nan[0, 0, 0, 0, 0] = math.nan
    with pytest.raises(ValueError, match="frames"):  # found in review: NaN passed the range test
        BackgroundModel.fit(nan)
    with pytest.raises(ValueError, match="var_floor"):
        BackgroundModel.fit(bg, var_floor=math.inf)
    with pytest.raises(ValueError, match="components"):
        BackgroundModel.fit(bg, components=True)
    with pytest.raises(ValueError, match="frames"):
        BackgroundModel.fit(bg[:, :0])  # no views
    with pytest.raises(ValueError, match="frames"):
        BackgroundModel.fit(bg[..., :0, :])  # empty images
    with pytest.raises(TypeError, match="generator"):
        BackgroundModel.fit(bg, init="random", generator="seed")


def test_random_init_takes_an_int_seed() -> None:
    bg = make_background(frames=6)
    a = BackgroundModel.fit(bg, init="random", generator=3)
    b = BackgroundModel.fit(bg, init="random", generator=torch.Generator().manual_seed(3))
    assert torch.equal(a.means, b.means)


# ---------------------------------------------------------------------- foreground
def test_foreground_matches_per_pixel_reference(device: torch.device, dtype: torch.dtype) -> None:
    bg = make_background(frames=12, size=(5, 6), seed=5)
    model = BackgroundModel.fit(bg).to(device, dtype)
    g = torch.Generator().manual_seed(6)
    frames = torch.where(torch.rand(3, 2, 1, 5, 6, generator=g) < 0.3,
                         torch.randint(0, 256, (3, 2, 3, 5, 6), generator=g, dtype=torch.uint8), bg[:3])
    for prior in (0.5, 0.05):
        fg = model.foreground(frames.to(device), prior_fg=prior)
        assert fg.shape == (3, 2, 5, 6) and fg.dtype == torch.bool
        m = model.to("cpu", torch.float64)
        for b, v, i, j in [(0, 0, 0, 0), (1, 1, 4, 5), (2, 0, 2, 3), (0, 1, 3, 1), (2, 1, 1, 4), (1, 0, 0, 5)]:
            want = reference.foreground_pixel(frames[b, v, :, i, j].double() / 255, m.means[v, :, :, i, j],
                                              m.variances[v, :, :, i, j], m.weights[v, :, i, j], prior)
            assert bool(fg[b, v, i, j]) == want
        assert fg.any() and not fg.all()


def test_foreground_rule_worked_example() -> None:
    # One grey Gaussian, mean 0.5, variance v: the density at the mean is (2 pi v)^(-1/2). With v = 1 / (2 pi)
    # that is exactly 1 = the uniform foreground density, so P(fg) >= P(bg) holds at the mean for prior 0.5.
    v = 1 / (2 * math.pi)
    model = BackgroundModel(torch.full((1, 1, 1, 1, 2), 0.5, dtype=torch.float64),
                            torch.full((1, 1, 1, 1, 2), v, dtype=torch.float64), torch.ones(1, 1, 1, 2,
                                                                                           dtype=torch.float64))
    at_mean = torch.full((1, 1, 1, 1, 2), 0.5, dtype=torch.float64)
    at_mean[..., 1] = 0.5 + 1e-3  # just off the mean: density < 1, foreground either way
    assert_close(model.log_likelihood(at_mean)[0, 0, 0, 0], torch.tensor(0.0, dtype=torch.float64), atol=1e-12,
                 rtol=0)
    assert model.foreground(at_mean, prior_fg=0.5).all()
    assert not model.foreground(at_mean, prior_fg=0.4)[..., 0].any()  # needs p_bg <= 0.4 / 0.6


def test_log_likelihood_is_the_mixture_density() -> None:
    bg = make_background(frames=10, size=(2, 3), seed=7)
    model = BackgroundModel.fit(bg).to(dtype=torch.float64)
    x = bg[:2].double() / 255
    ll = model.log_likelihood(bg[:2])
    assert ll.shape == (2, 2, 2, 3)
    b, v, i, j = 1, 0, 1, 2
    mu, var = model.means[v, :, :, i, j].tolist(), model.variances[v, :, :, i, j].tolist()
    xs = x[b, v, :, i, j].tolist()
    dens = sum(float(model.weights[v, g, i, j]) * math.exp(sum(
        -0.5 * ((xs[c] - mu[g][c]) ** 2 / var[g][c] + math.log(2 * math.pi * var[g][c])) for c in range(3)))
        for g in range(3))
    assert abs(float(ll[b, v, i, j]) - math.log(dens)) < 1e-9


def test_single_frame_and_batch() -> None:
    bg = make_background()
    model = BackgroundModel.fit(bg)
    assert model.foreground(bg[0]).shape == (1, 2, 6, 8)
    assert torch.equal(model.foreground(bg[0]), model.foreground(bg[:1]))


def test_foreground_errors() -> None:
    bg = make_background()
    model = BackgroundModel.fit(bg)
    with pytest.raises(ValueError, match="frames"):
        model.foreground(bg[:, :, :, :5])  # another size than fitted: an error, not a broadcast
    with pytest.raises(ValueError, match="frames"):
        model.foreground(bg[:, :1])  # another number of views
    with pytest.raises(ValueError, match="frames"):
        model.foreground(bg[:, :, :, :1, :1])  # (H, W) = (1, 1) would broadcast
    with pytest.raises(ValueError, match="prior_fg"):
        model.foreground(bg, prior_fg=1.0)
    with pytest.raises(ValueError, match="open_px"):
        model.foreground(bg, open_px=-1)
    with pytest.raises(ValueError, match="min_blob_px"):
        model.foreground(bg, min_blob_px=1.5)
    with pytest.raises(TypeError, match="frames"):
        model.log_likelihood(bg.numpy())
    with pytest.raises(ValueError, match="frames"):  # found in review: 0-255 floats were all foreground
        model.foreground(bg.float())
    nan = bg.float() / 255
    nan[0, 0, 0, 0, 0] = math.nan
    with pytest.raises(ValueError, match="frames"):
        model.log_likelihood(nan)


def test_empty_batches_give_empty_results() -> None:
    bg = make_background()
    model = BackgroundModel.fit(bg)
    assert model.foreground(bg[:0]).shape == (0, 2, 6, 8)
    assert model.log_likelihood(bg[:0]).shape == (0, 2, 6, 8)


def test_shadows() -> None:
    # Background grey-green (0.4, 0.6, 0.5) with sigma 0.01: a copy at 70 % brightness is a shadow for tau 0.5
    # (ratio in [0.5, 1], no colour change); 30 % is too dark; a colour change is foreground either way.
    mean = torch.tensor([0.4, 0.6, 0.5], dtype=torch.float64)
    model = BackgroundModel(mean.reshape(1, 1, 3, 1, 1).expand(1, 1, 3, 1, 4).contiguous(),
                            torch.full((1, 1, 3, 1, 4), 1e-4, dtype=torch.float64),
                            torch.ones(1, 1, 1, 4, dtype=torch.float64))
    pixels = torch.stack([mean, 0.7 * mean, 0.3 * mean, torch.tensor([0.6, 0.3, 0.5], dtype=torch.float64)], -1)
    frame = pixels.reshape(1, 1, 3, 1, 4)
    assert model.foreground(frame).tolist() == [[[[False, True, True, True]]]]
    assert model.foreground(frame, shadow_tau=0.5).tolist() == [[[[False, False, True, True]]]]
    with pytest.raises(ValueError, match="shadow_tau"):
        model.foreground(frame, shadow_tau=1.5)


def test_accelerator_path_gives_the_same_masks(monkeypatch: pytest.MonkeyPatch) -> None:
    # The CPU path decides most pixels by their dominant component; accelerators evaluate every mixture.
    import limbtorch.silhouette.model as silhouette

    bg = make_background(frames=12, size=(9, 11), seed=9)
    model = BackgroundModel.fit(bg)
    g = torch.Generator().manual_seed(10)
    frames = torch.where(torch.rand(3, 2, 1, 9, 11, generator=g) < 0.4,
                         (bg[:3].float() * 0.7).to(torch.uint8), bg[:3])  # darker patches: shadows and not
    frames[0, 0, :, :3] = 255
    compact = [model.foreground(frames), model.foreground(frames, shadow_tau=0.5)]
    monkeypatch.setattr(silhouette, "_COMPACT_ON_CPU", False)
    dense = [model.foreground(frames), model.foreground(frames, shadow_tau=0.5)]
    assert all(torch.equal(a, b) for a, b in zip(compact, dense, strict=True))
    assert compact[0].any() and (compact[0] & ~compact[1]).any()  # some pixels are shadows


def test_clean_masks_errors() -> None:
    from limbtorch.silhouette import clean_masks

    with pytest.raises(TypeError, match="masks"):
        clean_masks(torch.zeros(1, 1, 4, 4))
    with pytest.raises(ValueError, match="masks"):
        clean_masks(torch.zeros(4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="close_px"):
        clean_masks(torch.zeros(1, 1, 4, 4, dtype=torch.bool), close_px=-2)


# ---------------------------------------------------------------------- clean-up
def test_clean_up_open_close_and_blobs() -> None:
    frames = torch.full((6, 1, 3, 20, 20), 100, dtype=torch.uint8)
    model = BackgroundModel.fit(frames)
    test = frames[:1].clone()
    test[..., 5:15, 5:15] = 250  # a 10 x 10 person
    test[..., 9, 9] = 100  # with a pinhole
    test[..., 1, 18] = 250  # and a speck
    raw = model.foreground(test)[0, 0]
    assert raw[1, 18] and not raw[9, 9]
    cleaned = model.foreground(test, open_px=1, close_px=1)[0, 0]
    assert not cleaned[1, 18] and cleaned[9, 9] and cleaned[5:15, 5:15].all()
    blobs = model.foreground(test, min_blob_px=2)[0, 0]
    assert not blobs[1, 18] and blobs[6, 6]


@pytest.mark.parametrize("seed", [8, 9, 10])
def test_remove_small_blobs_matches_opencv(seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    masks = torch.rand(3, 2, 37, 53, generator=g) < 0.45
    masks[-1, -1, -1, -1] = True  # found in review: a foreground last pixel leaked labels into the background
    for min_px in (2, 6):
        kept = remove_small_blobs(masks, min_px)
        for b in range(3):
            for v in range(2):
                m = masks[b, v].numpy().astype(np.uint8)
                n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
                big = np.isin(labels, [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_px])
                assert np.array_equal(kept[b, v].numpy(), big)


def test_remove_small_blobs_review_example() -> None:
    s = torch.tensor([[0, 0, 1], [1, 0, 1], [0, 0, 1]], dtype=torch.bool)
    assert remove_small_blobs(s, 2).tolist() == [[False, False, True], [False, False, True], [False, False, True]]


@pytest.mark.parametrize("radius", [1, 2, 3])
def test_open_close_match_opencv_at_the_image_border(radius: int) -> None:
    # OpenCV's morphology ignores the pixels outside the image; found in review: closing with a zero border
    # ate foreground that touches the edge (a person cut off by the frame).
    from limbtorch.silhouette import clean_masks

    g = torch.Generator().manual_seed(radius)
    masks = torch.rand(2, 2, 23, 31, generator=g) < 0.6
    masks[0, 0] = False
    masks[0, 0, 12:, 5:14] = True  # a blob on the bottom edge
    masks[0, 1] = True  # all foreground
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    for op, flag in (("open_px", cv2.MORPH_OPEN), ("close_px", cv2.MORPH_CLOSE)):
        ours = clean_masks(masks, **{op: radius})
        for b in range(2):
            for v in range(2):
                want = cv2.morphologyEx(masks[b, v].numpy().astype(np.uint8), flag, kernel)
                assert np.array_equal(ours[b, v].numpy(), want.astype(bool)), (op, b, v)


def test_remove_small_blobs_long_snake() -> None:
    # A one-pixel-wide serpentine of 10 rows: connected end to end, so a long chain for label propagation.
    m = torch.zeros(21, 30, dtype=torch.bool)
    m[::2, 1:-1] = True
    m[1::4, -2] = True
    m[3::4, 1] = True
    assert torch.equal(remove_small_blobs(m, int(m.sum())), m)
    assert not remove_small_blobs(m, int(m.sum()) + 1).any()


# ---------------------------------------------------------------------- state
def test_state_dict_round_trip_and_files(tmp_path) -> None:
    model = BackgroundModel.fit(make_background())
    again = BackgroundModel.from_state_dict(model.state_dict())
    assert torch.equal(again.means, model.means) and again.var_floor == model.var_floor
    path = tmp_path / "bg.safetensors"
    model.save(path)
    loaded = BackgroundModel.load(path)
    assert torch.equal(loaded.variances, model.variances) and torch.equal(loaded.weights, model.weights)
    (tmp_path / "bad.safetensors").write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="bad.safetensors"):
        BackgroundModel.load(tmp_path / "bad.safetensors")
    state = model.state_dict()
    del state["weights"]
    with pytest.raises(ValueError, match="weights"):
        BackgroundModel.from_state_dict(state)
    state = model.state_dict()
    state["meta_json"] = torch.frombuffer(bytearray(b'{"format": "limbtorch-background", "version": 99, '
                                                    b'"var_floor": 1e-4}'), dtype=torch.uint8)
    with pytest.raises(ValueError, match="version 99"):
        BackgroundModel.from_state_dict(state)
    for meta in (b'{"format": "limbtorch-background", "version": 1}', b'[1, 2]',
                 b'{"format": "limbtorch-background", "version": 1, "var_floor": null}'):
        state["meta_json"] = torch.frombuffer(bytearray(meta), dtype=torch.uint8)
        with pytest.raises(ValueError, match="state"):  # found in review: KeyError, AttributeError, TypeError
            BackgroundModel.from_state_dict(state)
    state = model.state_dict()
    state["meta_json"] = state["meta_json"].float()
    with pytest.raises(ValueError, match="meta_json"):
        BackgroundModel.from_state_dict(state)
    for key, bad in (("means", math.nan), ("variances", 0.0), ("variances", -1.0), ("weights", math.inf)):
        state = model.state_dict()
        state[key] = state[key].clone()
        state[key].view(-1)[0] = bad
        with pytest.raises(ValueError, match=key):
            BackgroundModel.from_state_dict(state)


def test_to_device_and_dtype(device: torch.device) -> None:
    bg = make_background()
    model = BackgroundModel.fit(bg)
    moved = model.to(device, torch.float64)
    assert moved.means.device.type == device.type and moved.means.dtype == torch.float64
    assert torch.equal(moved.foreground(bg.to(device)).cpu(), model.foreground(bg))
    with pytest.raises(ValueError, match="variances"):
        BackgroundModel(model.means, model.variances.double(), model.weights)


# ---------------------------------------------------------------------- the built-in capture
def test_synthetic_capture_foreground_iou() -> None:
    from limbtorch import body
    from limbtorch.synthetic import make_capture

    cap = make_capture(frames=60, views=4, size=(120, 160), seed=0, background_frames=30)
    model = BackgroundModel.fit(cap.background())
    idx = list(range(0, 60, 12))
    truth, limbs = cap.true_masks(idx), cap.true_limbs(idx)
    fg = model.foreground(cap.frames(idx))
    iou = (fg & truth).flatten(2).sum(-1) / (fg | truth).flatten(2).sum(-1)  # (B, V)
    # Measured at 640 x 480 (python -m benchmarks silhouette): >= 0.997 per view; here, 120 x 160: >= 0.98.
    assert (iou >= 0.95).all(), iou
    for k in range(len(body.LIMB_NAMES)):  # every limb region is found, not just the torso
        region = limbs == k
        if region.sum() > 20:
            assert (fg & region).sum() / region.sum() >= 0.95, body.LIMB_NAMES[k]
