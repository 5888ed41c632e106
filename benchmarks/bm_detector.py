"""Detector speed, on the CPU (or ``python -m benchmarks --device cuda``): ``Detector.propose`` for one frame (7 limbs,
4 views at 640x480, up to 2,048 scored candidates per limb; the metric reports how many) with the default
person-relative search and per-view appearance, the same with the paper's composite appearance, with the paper's world
boxes and composite (the paper's detector, the same fitted models, every view required, no left/right rule, twins not
kept apart, no support or elbow rule), with crops that also hold the silhouette's (``silhouette_channel=True``, fitted
on the same frames), with every view required (``min_views=None``), without the left/right rule (``sides="any"``) and
with ``occlusion``, against a naive reference that scores the same candidates one at a time in a Python loop (crop each
view, normalise, eigen log-likelihoods); and the share of the machine's ceiling that two stages reach, both as
``propose`` runs them (view by view): crop sampling (``crop_views``) against a bare ``grid_sample`` of the same size,
and eigen scoring (``RatioBank.log_ratio_views``, its matmul FLOPs) against a bare batched matmul of the same size, for
the default per-view appearance (the V views of the L limbs one batch of single-view crops) and the paper's composite;
and the host round trips of one ``propose`` (``host_round_trips``: one frame; ``_batch``: 8 frames, 4 per batch), each a
synchronisation on an accelerator; and 32 frames in one call of 32 frames per batch (``propose_32_frames``, frames per
second). On a GPU the naive loop is left out (minutes of per-candidate kernel launches)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors import safe_open
from torch.overrides import TorchFunctionMode

import limbtorch as lt
from benchmarks._detector_setup import bench_device, capture, fitted_detector, stage_inputs
from benchmarks.harness import Case, Metric
from limbtorch.crops import crop_views, with_silhouettes
from limbtorch.scoring import score_points
from tests.reference import score_candidates_loop

__all__ = ["cases"]

_GROUP = "detector"
_BATCH_FRAMES = 32  # frames of the batched call (frames/s; issue 19's GPU goal: >= 500 at 4 views, 640 x 480)


def _naive_propose(det, frames, limit: int | None):
    """The reference: the same stages, but the candidates scored one at a time (first ``limit`` per limb)."""
    images, points, valid, silhouettes = stage_inputs(det, frames)
    if limit is not None:
        points, valid = points[:, :, :limit], valid[:, :, :limit]
    scores = score_candidates_loop(det, images, points, valid, masks=silhouettes)  # (1, L, N)
    return scores.topk(min(det.config.top_k, scores.shape[-1]), dim=-1)


def _counts(det, frames) -> dict[str, float | str]:
    images, points, valid, silhouettes = stage_inputs(det, frames)
    per_limb = valid.sum(-1)[0]
    batched = score_points(images, det.rig, det.models, points, valid, crop_size_px=det.config.crop_size_px,
                           chunk_points=det.config.chunk_points, appearance=det.config.appearance,
                           silhouettes=silhouettes)
    subset = slice(0, 64)
    cpu = det.to("cpu")  # the per-candidate reference runs on the CPU, whatever device the detector is on
    looped = score_candidates_loop(cpu, images.cpu(), points[:, :, subset].cpu(), valid[:, :, subset].cpu(),
                                   masks=None if silhouettes is None else silhouettes.cpu())
    ok = torch.isfinite(looped)
    agree = (batched[:, :, subset].cpu()[ok] - looped[ok]).abs().max() / looped[ok].abs().max().clamp_min(1)
    out = {f"scored_{n}": int(c) for n, c in zip(det.limbs, per_limb, strict=True)}
    out.update(min_scored_per_limb=int(per_limb.min()), naive_vs_batched_max_rel_diff=float(agree))
    return out


def _model_file(det) -> dict[str, float | str]:
    """The saved model's size, MB, and what it holds: the per-pixel silhouette model and the limb models (eigen
    pairs of both appearances, pose tables, the person search)."""
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "model.safetensors"
        det.save(path)
        sizes: dict[str, int] = {}
        with safe_open(path, framework="pt") as f:
            for key in f.keys():  # noqa: SIM118 (safe_open has keys(), not iteration)
                part = "silhouette_model" if key.startswith("background.") else "limb_models"
                tensor = f.get_tensor(key)
                sizes[part] = sizes.get(part, 0) + tensor.numel() * tensor.element_size()
        return {"file_mb": round(path.stat().st_size / 1e6, 2), **{f"{k}_mb": round(v / 1e6, 2) for k, v in
                                                                    sizes.items()}}


_TO_HOST = ("item", "tolist", "cpu", "numpy", "__bool__", "__int__", "__float__", "__index__")  # tensor -> Python


def _host_round_trips(detector: lt.Detector, frames: torch.Tensor) -> dict[str, float | str]:
    """What one ``propose`` call reads back to the host: calls of the tensor methods that hand Python a value
    (``_TO_HOST``: ``.item()``, ``.tolist()``, ``.cpu()``, ``bool(t)``, ``int(t)``, ...), of ``nonzero`` and of
    indexing by a bool mask (``mask_index``: ``x[mask]``, ``x[mask] = y``; both shapes depend on the data), each a
    synchronisation on an accelerator; counted on this device, after one call that builds what the detector caches
    (its ray table), by wrapping the methods for the call and, for the indexing, a ``TorchFunctionMode`` (a
    ``__getitem__`` set on ``torch.Tensor`` would make every tensor a sequence to ``torch.tensor``'s list parser,
    for good); a conversion made inside another one counts once. Syncs made inside C++ (``bincount`` on CUDA
    reads its maximum) are not seen."""
    detector.propose(frames)
    counts = dict.fromkeys((*_TO_HOST, "nonzero", "mask_index"), 0)
    originals = {name: getattr(torch.Tensor, name) for name in (*_TO_HOST, "nonzero")}
    inside = [False]

    def counting(name: str, method):
        def wrapper(self, *args, **kwargs):
            if inside[0]:
                return method(self, *args, **kwargs)
            inside[0] = True
            try:
                counts[name] += 1
                return method(self, *args, **kwargs)
            finally:
                inside[0] = False
        return wrapper

    class MaskIndexing(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            if func in (torch.Tensor.__getitem__, torch.Tensor.__setitem__) and not inside[0]:
                parts = args[1] if isinstance(args[1], tuple) else (args[1],)
                counts["mask_index"] += any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in parts)
            return func(*args, **(kwargs or {}))

    function = torch.nonzero
    try:
        for name, method in originals.items():
            setattr(torch.Tensor, name, counting(name, method))
        torch.nonzero = counting("nonzero", function)
        with MaskIndexing():
            detector.propose(frames)
    finally:
        for name, method in originals.items():
            setattr(torch.Tensor, name, method)
        torch.nonzero = function
    return {"total": sum(counts.values()), **{k.strip("_"): v for k, v in counts.items()}}


def _local_grid(batch: int, crops: int, size: tuple[int, int]) -> torch.Tensor:
    """A grid_sample grid (batch, crops * h, w, 2) of h x w lattices around random centres, 1-3 px apart at
    640 x 480: the access pattern of the crops (a uniform random grid would measure cache misses instead)."""
    h, w = size
    g = torch.Generator().manual_seed(0)
    centre = torch.rand(batch, crops, 1, 1, 2, generator=g) * 1.8 - 0.9
    spacing = (torch.rand(batch, crops, 1, 1, 1, generator=g) * 2 + 1) * 2 / 640
    lattice = torch.stack(torch.meshgrid(torch.arange(w) - (w - 1) / 2, torch.arange(h) - (h - 1) / 2,
                                         indexing="xy"), -1)  # (h, w, 2)
    return (centre + spacing * lattice).reshape(batch, crops * h, w, 2)


def _flops_scoring(bank, batch: int, n: int) -> float:
    """Multiply-adds x 2 of a scoring matmul: (batch, N, D) x (batch, D, M1 + M2 + 2), batch = L for the
    composite bank, V x L for the per-view one (bank.weights: (L, D, M1 + M2 + 2))."""
    return 2.0 * batch * n * bank.weights.shape[1] * bank.weights.shape[2]


def cases(quick: bool) -> list[Case | Metric]:
    """propose vs naive loop; crop and scoring stages vs bare kernels."""
    cap = capture(seed=0)
    device = bench_device()  # python -m benchmarks --device
    det = fitted_detector(cap, range(500), lt.DetectorConfig(), "seed0-600").to(device)  # the accuracy benchmark's
    frames = cap.frames([550]).to(device)
    batch = cap.frames(list(range(550, 550 + _BATCH_FRAMES))).to(device)
    batched = det.with_config(frames_per_batch=_BATCH_FRAMES)
    every_view = det.with_config(min_views=None)  # the paper's rule: a candidate on every view's silhouette
    sides_any = det.with_config(sides="any")  # no left/right rule
    world = det.with_config(search="world", appearance="composite", min_views=None, sides="any",
                            apart_m=None, support_m=None, elbow_deg=None, silhouette_cost=None,
                            joint_sigma_m=None)  # the paper's
    channel = fitted_detector(cap, range(500), lt.DetectorConfig(silhouette_channel=True), "seed0-600").to(device)
    occlusion = det.with_config(occlusion=True)
    composite = det.with_config(appearance="composite")
    images, points, valid, silhouettes = stage_inputs(det, frames)
    b, n_limbs, n, _ = points.shape
    extents = det.models.extents.repeat_interleave(n, 0)
    flat = points.reshape(b, n_limbs * n, 3)
    h, w = det.config.crop_size_px
    views = det.rig.num_views
    crop_views_of_points, _ = crop_views(images, det.rig, flat, extents, (h, w), chunk_points=det.config.chunk_points,
                                         silhouettes=silhouettes)
    blocks = crop_views_of_points.reshape(views, b, n_limbs, n, -1)  # (V, B, L, N, D / V), as propose scores
    d = views * blocks.shape[-1]
    stacked = with_silhouettes(images, silhouettes)  # the image's channels and the silhouette's, as crops sample
    bare_input = stacked.reshape(b * views, *stacked.shape[2:])
    bare_grid = _local_grid(b * views, n_limbs * n, (h, w)).to(device)
    m = det.models.ratio.weights.shape[2]
    bare_a = torch.randn(n_limbs, n, d, device=device)
    bare_b = torch.randn(n_limbs, d, m, device=device)
    per_view = blocks.flatten(0, 1)[None]  # (1, V * B, L, N, D / V): the default appearance scores views as a batch
    view_bank = det.models.view_ratio
    bare_view_a = torch.randn(views * n_limbs, n, d // views, device=device)
    bare_view_b = torch.randn(views * n_limbs, d // views, view_bank.weights.shape[2], device=device)
    flops, view_flops = _flops_scoring(det.models.ratio, n_limbs, n), _flops_scoring(view_bank, views * n_limbs, n)
    limit = 64 if quick else None
    naive_items = n_limbs * (limit or n)
    samples = b * views * n_limbs * n * h * w
    params = {"views": views, "size": [480, 640], "limbs": n_limbs, "candidates_per_limb": n,
              "crop_px": [h, w], "D": d}
    return [
        Metric(_GROUP, "scored_candidates", lambda: _counts(det, frames), params),
        Metric(_GROUP, "model_file", lambda: _model_file(det), {**params, "training_frames": 500}),
        Metric(_GROUP, "host_round_trips", lambda: _host_round_trips(det, frames), params),
        Metric(_GROUP, "host_round_trips_batch", lambda: _host_round_trips(det, batch[:8]),
               {**params, "frames": 8, "frames_per_batch": det.config.frames_per_batch}),
        Case(_GROUP, "propose_one_frame", lambda: det.propose(frames), params, items=1, repeats=5),
        Case(_GROUP, "propose_one_frame_world", lambda: world.propose(frames),
             {**params, "search": "world", "appearance": "composite", "min_views": "all", "sides": "any",
              "apart_m": None, "support_m": None, "elbow_deg": None, "silhouette_cost": None, "joint_sigma_m": None},
             reference="propose_one_frame", items=1, repeats=5),
        Case(_GROUP, "propose_one_frame_silhouette_channel", lambda: channel.propose(frames),
             {**params, "D": channel.models.appearance[0].dim, "silhouette_channel": True},
             reference="propose_one_frame", items=1, repeats=5),
        Case(_GROUP, "propose_one_frame_composite", lambda: composite.propose(frames),
             {**params, "appearance": "composite"}, reference="propose_one_frame", items=1, repeats=5),
        Case(_GROUP, "propose_one_frame_occlusion", lambda: occlusion.propose(frames), {**params, "occlusion": True},
             reference="propose_one_frame", items=1, repeats=5),
        Case(_GROUP, "propose_one_frame_every_view", lambda: every_view.propose(frames),
             {**params, "min_views": "all"}, reference="propose_one_frame", items=1, repeats=5),
        Case(_GROUP, "propose_one_frame_sides_any", lambda: sides_any.propose(frames), {**params, "sides": "any"},
             reference="propose_one_frame", items=1, repeats=5),
        Case(_GROUP, f"propose_{_BATCH_FRAMES}_frames", lambda: batched.propose(batch),
             {**params, "frames": _BATCH_FRAMES, "frames_per_batch": _BATCH_FRAMES}, items=_BATCH_FRAMES, repeats=3),
        *([Case(_GROUP, "naive_loop_propose", lambda: _naive_propose(det, frames, limit),
                {**params, "candidates_scored": naive_items}, reference="propose_one_frame", items=1, repeats=1)]
          if device.type == "cpu" else []),  # the per-candidate loop: minutes of kernel launches on a GPU
        Case(_GROUP, "bare_grid_sample", lambda: F.grid_sample(bare_input, bare_grid, align_corners=False),
             {"samples": samples}, items=samples, repeats=5),
        Case(_GROUP, "crop_stage", lambda: crop_views(images, det.rig, flat, extents, (h, w),
                                                      chunk_points=det.config.chunk_points, silhouettes=silhouettes),
             {"samples": samples}, reference="bare_grid_sample", items=samples, repeats=5),
        Case(_GROUP, "bare_matmul", lambda: torch.bmm(bare_view_a, bare_view_b), {"flops": view_flops},
             items=int(view_flops), repeats=5),
        Case(_GROUP, "scoring_stage", lambda: view_bank.log_ratio_views(per_view),
             {"flops": view_flops, "appearance": "views"}, reference="bare_matmul", items=int(view_flops), repeats=5),
        Case(_GROUP, "bare_matmul_composite", lambda: torch.bmm(bare_a, bare_b), {"flops": flops},
             items=int(flops), repeats=5),
        Case(_GROUP, "scoring_stage_composite", lambda: det.models.ratio.log_ratio_views(blocks),
             {"flops": flops, "appearance": "composite"}, reference="bare_matmul_composite", items=int(flops),
             repeats=5),
    ]
