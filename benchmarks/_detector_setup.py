"""Shared inputs of the detector benchmarks: the built-in capture and a detector fitted on it, cached on disk.

Fitting on 500 frames at 640x480 takes minutes, so a fitted model is kept in ``benchmarks/.cache/`` (git-ignored)
under a name that holds every setting it depends on (the config less ``_RUN_ONLY``, the settings the fit does not
depend on); delete the folder to refit.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, replace
from pathlib import Path

import torch

import limbtorch as lt
from limbtorch.carving import sample_candidates
from limbtorch.crops import to_float_images
from limbtorch.io.model import FORMAT_VERSION
from limbtorch.person import INNER_MARGIN_M

__all__ = ["bench_device", "capture", "fitted_detector", "stage_inputs"]

_CACHE = Path(__file__).resolve().parent / ".cache"
# what training never reads, or reads without changing the result
_RUN_ONLY = ("appearance", "occlusion", "sides", "apart_m", "elbow_deg", "silhouette_cost", "joint_sigma_m",
             "support_m", "support_temperature", "off_axis", "top_k", "refine_top", "max_candidates", "chunk_points")


def bench_device() -> torch.device:
    """Where the timing groups that follow it (``detector``, ``scaling``) run their detectors and frames:
    ``python -m benchmarks --device cuda`` sets it (``LIMBTORCH_BENCH_DEVICE``); the CPU by default. Models are
    fitted (and cached) on the CPU, then moved."""
    name = os.environ.get("LIMBTORCH_BENCH_DEVICE", "cpu")
    if name not in ("cpu", "cuda"):
        raise ValueError(f"LIMBTORCH_BENCH_DEVICE: expected 'cpu' or 'cuda', got {name!r}")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("LIMBTORCH_BENCH_DEVICE: 'cuda' asked for, but torch sees no CUDA device")
    return torch.device(name)


def capture(seed: int, frames: int = 600, size: tuple[int, int] = (480, 640)) -> lt.synthetic.SyntheticCapture:
    """The built-in capture of subject ``seed``, 4 views."""
    return lt.synthetic.make_capture(frames=frames, views=4, size=size, seed=seed)


def fitted_detector(cap: lt.Capture | list[lt.Capture], train: range | list[range], config: lt.DetectorConfig,
                    key: str) -> lt.Detector:
    """A detector fitted on ``train`` frames of ``cap`` (or of each of several captures, pooled), loaded from the
    cache when fitted before (with ``config``'s run-time settings)."""
    fitting = json.dumps({k: v for k, v in asdict(config).items() if k not in _RUN_ONLY})
    digest = hashlib.sha256(f"{key}|{list(train)}|{fitting}|{lt.__version__}|{FORMAT_VERSION}|{INNER_MARGIN_M}".encode()
                            ).hexdigest()[:12]  # a new model format: fitted again
    path = _CACHE / f"detector-{digest}.safetensors"
    if path.exists():
        det = lt.Detector.load(path)
        return lt.Detector(replace(det.config, **{k: getattr(config, k) for k in _RUN_ONLY}), det.rig,
                           det.background, det.models)
    det = lt.Detector.fit(cap, train, config, progress=False)
    _CACHE.mkdir(exist_ok=True)
    det.save(path)
    return det


def stage_inputs(det: lt.Detector, frames: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Silhouettes, the carving search and the candidate subset of (B, V, 3, H, W) frames, as ``propose`` makes them:
    float images, candidates (B, L, N, 3), their valid mask (B, L, N) and the silhouettes the crops hold (B, V, H, W)
    (None without ``config.silhouette_channel``)."""
    cfg = det.config
    masks = det.background.foreground(frames, prior_fg=cfg.fg_prior)
    boxes, _ = det.search_boxes(frames, masks)
    cand = sample_candidates(masks, det.rig, boxes, cfg.n_rays, cfg.step_m,
                             torch.Generator(device=det.rig.device).manual_seed(cfg.seed), rays=det.ray_table(),
                             max_candidates=cfg.max_candidates)
    return (to_float_images(frames, grey=cfg.grey), cand.points, cand.valid,
            masks if cfg.silhouette_channel else None)
