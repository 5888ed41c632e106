"""Silhouettes, CPU: ``BackgroundModel`` (per-pixel 3-Gaussian mixtures, fitted by EM where one Gaussian is not
enough; ``one_gaussian_share``: the pixels where it is) against OpenCV's ``createBackgroundSubtractorMOG2`` trained
on the same background frames, on the built-in capture (4 views at 640 x 480, seed 0). Fit: 100 background frames;
float32 and MOG2 alternated, the best of two runs each (MOG2's learning only: the frames' conversion to OpenCV's
layout is timed apart). Foreground: one frame of 4 views; MOG2 is applied view by
view with learningRate=0 (classification only) and with its default learning rate. Accuracy: IoU of each method's
mask with the exact person masks on 10 frames spread through the capture, per view (median over frames), and the
share of each limb's true pixels detected; MOG2's shadow label (127) counted as background (OpenCV's convention)
and, separately, as foreground.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import cv2
import numpy as np
import torch

from benchmarks.harness import Case, Metric
from limbtorch import body
from limbtorch.silhouette import BackgroundModel

__all__ = ["cases"]

_GROUP = "silhouette"


def _capture(quick: bool):  # noqa: ANN202 - a SyntheticCapture
    from limbtorch.synthetic import make_capture

    size = (120, 160) if quick else (480, 640)
    return make_capture(frames=200, views=4, size=size, seed=0, background_frames=20 if quick else 100)


def _mog2(background: np.ndarray) -> list:
    """One MOG2 per view, trained on (T, V, H, W, 3) RGB frames with OpenCV's default learning rate."""
    subs = [cv2.createBackgroundSubtractorMOG2() for _ in range(background.shape[1])]
    for frame in background:  # MOG2 learns frame by frame
        for sub, image in zip(subs, frame, strict=True):
            sub.apply(image)
    return subs


def _hwc(frames: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(frames.permute(0, 1, 3, 4, 2).numpy()[..., ::-1])  # RGB -> BGR, (B, V, H, W, 3)


def cases(quick: bool) -> list[Case | Metric]:
    cap = _capture(quick)
    background = cap.background()  # (T, V, 3, H, W) uint8
    t, v, _, h, w = background.shape
    frames = cap.frames([0])
    model = BackgroundModel.fit(background)
    subs = _mog2(_hwc(background))
    image = _hwc(frames)[0]  # (V, H, W, 3)
    params = {"views": v, "size": [h, w], "components": 3}

    def fit_metric() -> dict[str, float | str]:
        def timed(fn: Callable[[], object]) -> float:
            start = time.perf_counter()
            fn()
            return time.perf_counter() - start

        out: dict[str, float | str] = {"frames": t, "ours_float64_s": timed(lambda: BackgroundModel.fit(background))}
        out["mog2_convert_s"] = timed(lambda: _hwc(background))  # the frames as OpenCV takes them: not counted below
        hwc = _hwc(background)
        ours, mog2 = [], []
        for _ in range(2):  # alternated, best of two: the shared machine's load shifts within the minute
            mog2.append(timed(lambda: _mog2(hwc)))
            ours.append(timed(lambda: BackgroundModel.fit(background, dtype=torch.float32)))
        out.update(ours_float32_s=min(ours), mog2_learn_s=min(mog2), float32_over_mog2=min(ours) / min(mog2))
        fitted = BackgroundModel.fit(background, dtype=torch.float32)
        out["one_gaussian_share"] = float((fitted.weights == 1 / fitted.components).all(1).double().mean())
        return out

    def accuracy_metric() -> dict[str, float | str]:
        idx = list(range(0, 200, 20))
        test, truth, limbs = cap.frames(idx), cap.true_masks(idx), cap.true_limbs(idx)
        ours = model.foreground(test)
        fresh = _mog2(_hwc(background))  # the timing cases taught the others frame 0
        labels = torch.from_numpy(np.stack([np.stack([s.apply(im, learningRate=0) for s, im in zip(fresh, f,
                                                                                                   strict=True)])
                                            for f in _hwc(test)]))  # (B, V, H, W) 0 / 127 / 255
        out: dict[str, float | str] = {}
        for name, mask in (("ours", ours), ("mog2", labels == 255), ("mog2_shadows_fg", labels > 0)):
            iou = (mask & truth).flatten(2).sum(-1) / (mask | truth).flatten(2).sum(-1).clamp_min(1)
            for view, value in enumerate(iou.double().median(0).values.tolist()):
                out[f"{name}_iou_view{view}"] = value
            out[f"{name}_iou_min"] = float(iou.min())
            for k, limb in enumerate(body.LIMB_NAMES):
                region = limbs == k
                if region.any():
                    out[f"{name}_recall_{limb}"] = float((mask & region).sum() / region.sum())
        return out

    return [
        Metric(_GROUP, "fit", fit_metric, {**params, "background_frames": t,
                                           "measured": "float64 once; float32 and MOG2 alternated, best of 2"}),
        Case(_GROUP, "mog2_apply_no_learning", lambda: [s.apply(im, learningRate=0) for s, im in
                                                        zip(subs, image, strict=True)], params, items=v * h * w),
        Case(_GROUP, "mog2_apply_learning", lambda: [s.apply(im) for s, im in zip(subs, image, strict=True)],
             params, reference="mog2_apply_no_learning", items=v * h * w),
        Case(_GROUP, "foreground", lambda: model.foreground(frames), params, reference="mog2_apply_no_learning",
             items=v * h * w),
        Case(_GROUP, "foreground_cleanup", lambda: model.foreground(frames, open_px=1, close_px=1, min_blob_px=50),
             {**params, "open_px": 1, "close_px": 1, "min_blob_px": 50}, reference="mog2_apply_no_learning",
             items=v * h * w),
        Case(_GROUP, "log_likelihood", lambda: model.log_likelihood(frames), params,
             reference="mog2_apply_no_learning", items=v * h * w),
        Metric(_GROUP, "synthetic_accuracy", accuracy_metric, {**params, "frames": "0, 20, ..., 180"}),
    ]
