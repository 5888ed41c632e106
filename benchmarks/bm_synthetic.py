"""Synthetic capture, CPU: rendering the built-in capture (``limbtorch.synthetic.make_capture``), 4 views at
640x480. The metric renders a whole capture once, as ``limbtorch synth`` does before writing PNGs (target:
600 frames x 4 views in 60 s on 2 cores); the cases time one 8-frame chunk with shading and noise, the same
chunk's geometry only (ray casting, nearest hit, part labels), and building a capture (camera rays, the room,
the noise bank). Frames are rendered on read, so every read of new indices renders.
"""

from __future__ import annotations

import time

import torch

from benchmarks.harness import Case, Metric
from limbtorch.synthetic import make_capture

__all__ = ["cases"]

_GROUP = "synthetic"
_SIZE = (480, 640)
_VIEWS = 4


def _whole_capture(frames: int) -> dict[str, float | str]:
    start = time.perf_counter()
    cap = make_capture(frames=frames, views=_VIEWS, size=_SIZE, seed=0, background_frames=0)
    setup = time.perf_counter() - start
    chunk = 16  # what Capture.save reads at once
    for first in range(0, frames, chunk):  # memory chunks
        cap.frames(list(range(first, min(first + chunk, frames))))
    total = time.perf_counter() - start
    return {"frames": frames, "setup_s": round(setup, 2), "total_s": round(total, 2),
            "frames_per_s": round(frames / total, 2), "views_per_s": round(frames * _VIEWS / total, 2),
            "projected_600_frames_s": round(setup + (total - setup) * 600 / frames, 1)}


def cases(quick: bool) -> list[Case | Metric]:
    """Whole-capture rendering metric and per-chunk timings."""
    frames = 48 if quick else 600
    cap = make_capture(frames=64, views=_VIEWS, size=_SIZE, seed=0, background_frames=0)
    index = torch.arange(16, 24)
    params = {"views": _VIEWS, "size": list(_SIZE), "frames_per_call": 8}
    return [
        Metric(_GROUP, "render_capture", lambda: _whole_capture(frames),
               {"views": _VIEWS, "size": list(_SIZE), "frames": frames}),
        Case(_GROUP, "render_8_frames", lambda: cap.render(index), params, items=8, repeats=5),
        Case(_GROUP, "geometry_8_frames", lambda: cap.render(index, shade=False), params,
             reference="render_8_frames", items=8, repeats=5),
        Case(_GROUP, "make_capture", lambda: make_capture(frames=600, views=_VIEWS, size=_SIZE, seed=1),
             {"views": _VIEWS, "size": list(_SIZE), "frames": 600}, repeats=3),
    ]
