"""Pictures: mosaics and PNG writing, and their refusals (found in review: raw cv2 errors, silent JPEGs)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from limbtorch.viz import eigen_figure, mosaic, write_png


def test_mosaic_pads_and_tiles() -> None:
    a, b, c = (np.full((h, w, 3), v, np.uint8) for h, w, v in ((4, 6, 10), (2, 3, 20), (5, 2, 30)))
    out = mosaic([a, b, c], columns=2)
    assert out.shape == (10, 12, 3) and out[0, 0, 0] == 10 and out[0, 6, 0] == 20 and out[5, 0, 0] == 30
    assert out[9, 11].tolist() == [0, 0, 0]  # the empty fourth tile
    for images, columns in (([], 2), ([a], 0), ([a], -1), ([a[..., 0]], 2)):
        with pytest.raises(ValueError):
            mosaic(images, columns)


def test_write_png_round_trip_and_refusals(tmp_path) -> None:
    image = np.zeros((4, 5, 3), np.uint8)
    image[..., 0] = 200  # red
    path = write_png(tmp_path / "sub" / "a.png", image)
    assert cv2.imread(str(path))[0, 0].tolist() == [0, 0, 200]  # BGR on disk
    (tmp_path / "dir.png").mkdir()
    for bad_path, bad_image in ((tmp_path / "a.jpg", image), (tmp_path / "noext", image),
                                (tmp_path / "dir.png", image), (tmp_path / "f.png", image.astype(np.float32)),
                                (tmp_path / "e.png", image[:0]), (tmp_path / "g.png", image[..., :2])):
        with pytest.raises(ValueError):
            write_png(bad_path, bad_image)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.png", "sub"]


def test_eigen_figure_draws_the_silhouette_channel_under_the_image(detector, silhouette_detector):
    size, views = detector.config.crop_size_px, detector.rig.num_views
    plain = eigen_figure({"head": detector.models.appearance[0]}, views, 1, size, scale=4)
    both = eigen_figure({"head": silhouette_detector.models.appearance[0]}, views, 1, size, scale=4,
                        silhouette=True)
    assert plain.shape[0] == size[0] * 4 + 8 and both.shape[0] == 2 * size[0] * 4 + 8  # one strip, then two
    assert both.dtype == np.uint8 and both.shape[2] == 3
    with pytest.raises(RuntimeError):  # the channel's values do not fit a one-channel layout
        eigen_figure({"head": silhouette_detector.models.appearance[0]}, views, 1, size)
