"""``Detector``: a thin composer of the stages (silhouettes -> carving -> crops -> eigen scores -> pose).

``fit_detector`` learns everything from a capture with 3D joints; ``Detector.propose`` runs detection. Every
step is a stage function a user can call alone (``limbtorch.silhouette``, ``.carving``, ``.crops``, ``.eigen``,
``.pose``).
"""

from __future__ import annotations

import json
import math
import operator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from limbtorch._check import as_generator, check_shape, check_tensor, check_unit_range
from limbtorch.body import PAPER_LIMB_NAMES, limb
from limbtorch.cameras import CameraRig
from limbtorch.carving import RayTable, _search_compact, ray_table
from limbtorch.crops import crop_vectors, crop_views, to_float_images
from limbtorch.eigen import EigenBank, EigenModel, RatioBank
from limbtorch.pose import PoseTable, nearest_pose
from limbtorch.proposals import Proposals
from limbtorch.silhouette import BackgroundModel

__all__ = ["Detector", "DetectorConfig"]


@dataclass(frozen=True)
class DetectorConfig:
    """Everything that sets how a detector is fitted and run. Units are in the names.

    Attributes:
        limbs: limb names to detect (``limbtorch.body.LIMB_NAMES``), the paper's seven by default.
        crop_size_px: (h, w) samples of each view's crop (all limbs share it, so they score in one batch). Crop
            and scoring cost grow with h * w; on the built-in capture (12, 12) scored 2.25x the samples for
            median errors 0.5-4 mm smaller (subject 0: 6-13 mm instead of 7-16 mm).
        crop_scale: each limb's square crop side is this times its median training length (min 2x radius).
        grey: crops from luma (True) or RGB (False).
        explained_variance: share of variance the eigen models keep (the paper's 80 %).
        box_margin_m: growth of each limb's box (the span of its training centres) on every side.
        n_rays: rays per limb and frame for the carving search.
        step_m: step along each ray (the paper's 5 cm).
        max_candidates: silhouette-consistent candidates scored per limb and frame (a random subset when the
            search finds more; fixed so that scoring has a fixed cost).
        top_k: proposals kept per limb and frame (the paper's 25).
        refine_top: score a 3x3x3 grid of offsets (step/3 apart) around each of this many best candidates and
            keep the best of each (the paper's suggested refinement below the step size; 0 = off).
        background_per_frame: non-limb crops per training frame and limb for the background eigen model.
        background_clearance_m: a background point lies this far outside the limb's surface, at least.
        background_components: Gaussians per pixel of the silhouette model.
        background_fit_frames: background frames (evenly spread) the silhouette model is fitted on by EM.
        fg_prior: prior probability of foreground for the silhouettes (0.5: P(fg) >= P(bg), the paper's rule).
        frames_per_batch: frames processed together (memory: their images, and frames x limbs x
            max_candidates crops).
        chunk_points: points per crop-sampling call on the CPU (its sample grid should stay in cache; results
            do not depend on it up to rounding).
        seed: seed of the generator used by ``fit`` and, by default, by ``propose``.
    """

    limbs: tuple[str, ...] = PAPER_LIMB_NAMES
    crop_size_px: tuple[int, int] = (8, 8)
    crop_scale: float = 1.2
    grey: bool = True
    explained_variance: float = 0.8
    box_margin_m: float = 0.15
    n_rays: int = 5000
    step_m: float = 0.05
    max_candidates: int = 2048
    top_k: int = 25
    refine_top: int = 5
    background_per_frame: int = 12
    background_clearance_m: float = 0.05
    background_components: int = 3
    background_fit_frames: int = 30
    fg_prior: float = 0.5
    frames_per_batch: int = 4
    chunk_points: int = 256
    seed: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.limbs, str):
            raise TypeError(f"limbs: expected a sequence of limb names, got the string {self.limbs!r}")
        object.__setattr__(self, "limbs", tuple(self.limbs))
        counts = ("n_rays", "max_candidates", "top_k", "refine_top", "background_per_frame", "background_components",
                  "background_fit_frames", "frames_per_batch", "chunk_points", "seed")
        for name in counts:
            object.__setattr__(self, name, _as_int(getattr(self, name), name))
        for name in ("crop_scale", "explained_variance", "box_margin_m", "step_m", "background_clearance_m",
                     "fg_prior"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name}: expected a finite number, got {value!r}")
        if not isinstance(self.grey, bool):
            raise TypeError(f"grey: expected a bool, got {type(self.grey).__name__}")
        if isinstance(self.crop_size_px, str):
            raise TypeError(f"crop_size_px: expected (h, w) ints, got {self.crop_size_px!r}")
        object.__setattr__(self, "crop_size_px", tuple(_as_int(v, "crop_size_px") for v in self.crop_size_px))
        if not 0 < self.fg_prior < 1:
            raise ValueError(f"fg_prior: expected a probability in (0, 1), got {self.fg_prior}")
        for name in self.limbs:
            limb(name)  # ValueError for an unknown limb name
        if not self.limbs or len(set(self.limbs)) != len(self.limbs):
            raise ValueError(f"limbs: expected distinct limb names, got {self.limbs}")
        if self.refine_top < 0:
            raise ValueError(f"refine_top: expected a non-negative count, got {self.refine_top}")
        positive = {"crop_scale": self.crop_scale, "step_m": self.step_m, "n_rays": self.n_rays,
                    "top_k": self.top_k, "max_candidates": self.max_candidates,
                    "background_per_frame": self.background_per_frame,
                    "background_fit_frames": self.background_fit_frames, "frames_per_batch": self.frames_per_batch,
                    "chunk_points": self.chunk_points, "background_components": self.background_components}
        for name, value in positive.items():
            if not value > 0:
                raise ValueError(f"{name}: expected a positive value, got {value}")
        if len(self.crop_size_px) != 2 or min(self.crop_size_px) < 2:
            raise ValueError(f"crop_size_px: expected (h, w) of at least 2 each, got {self.crop_size_px}")
        if not 0 < self.explained_variance <= 1:
            raise ValueError(f"explained_variance: expected a share in (0, 1], got {self.explained_variance}")
        if self.box_margin_m < 0 or self.background_clearance_m < 0:
            raise ValueError("box_margin_m, background_clearance_m: expected non-negative distances")

    def to_json(self) -> str:
        """The config as JSON (for model files)."""
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> DetectorConfig:
        """Inverse of ``to_json``; unknown keys raise ValueError."""
        values = json.loads(text)
        known = set(cls.__dataclass_fields__)
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"config: unknown keys {sorted(unknown)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


@dataclass(frozen=True)
class LimbModels:
    """Fitted per-limb state, L limbs in ``config.limbs`` order.

    boxes: (L, 2, 3) where each limb's centre can be, metres.
    extents: (L, 2) crop (height_m, width_m).
    appearance: L eigen models of limb crops; background: L eigen models of non-limb crops.
    poses: L pose tables.
    ratio: (derived) both eigen models of every limb stacked for one-matmul scoring.
    """

    boxes: Tensor
    extents: Tensor
    appearance: tuple[EigenModel, ...]
    background: tuple[EigenModel, ...]
    poses: tuple[PoseTable, ...]
    ratio: RatioBank = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n_limbs = len(self.appearance)
        if not (len(self.background) == len(self.poses) == n_limbs):
            raise ValueError(f"models: expected as many background models and pose tables as appearance models "
                             f"({n_limbs}), got {len(self.background)} and {len(self.poses)}")
        check_shape(self.boxes, f"{n_limbs} 2 3", "boxes")
        check_shape(self.extents, f"{n_limbs} 2", "extents")
        if not bool(torch.isfinite(self.boxes).all()) or bool((self.boxes[:, 0] > self.boxes[:, 1]).any()):
            raise ValueError("boxes: expected finite [min_xyz, max_xyz] with min <= max")
        if not bool(((self.extents > 0) & (self.extents < math.inf)).all()):
            raise ValueError("extents: expected positive finite crop sizes")
        ratio = RatioBank.pair(EigenBank.stack(self.appearance), EigenBank.stack(self.background))
        object.__setattr__(self, "ratio", ratio)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> LimbModels:
        """A copy on ``device`` / in ``dtype``."""
        return LimbModels(self.boxes.to(device=device, dtype=dtype), self.extents.to(device=device, dtype=dtype),
                          tuple(m.to(device, dtype) for m in self.appearance),
                          tuple(m.to(device, dtype) for m in self.background),
                          tuple(p.to(device, dtype) for p in self.poses))


class Detector:
    """Finds limbs in 3D from calibrated multi-view frames; returns scored proposals per limb and frame.

    Build one with ``Detector.fit(capture, frames, config)`` or ``Detector.load(path)``.
    """

    def __init__(self, config: DetectorConfig, rig: CameraRig, background: BackgroundModel | None,
                 models: LimbModels) -> None:
        if len(models.appearance) != len(config.limbs):
            raise ValueError(f"models: expected one per limb of the config ({len(config.limbs)}), got "
                             f"{len(models.appearance)}")
        if background is not None and (background.num_views != rig.num_views
                                       or background.image_size != rig.max_image_size):
            raise ValueError(f"background: expected {rig.num_views} views of {rig.max_image_size}, got "
                             f"{background.num_views} of {background.image_size}")
        self.config = config
        self.rig = rig
        self.background = background
        self.models = models
        self._rays: RayTable | None = None

    # ------------------------------------------------------------------ building
    @classmethod
    def fit(cls, capture: Any, frames: range | list[int] | None = None, config: DetectorConfig | None = None, *,
            progress: bool = True) -> Detector:
        """Learn boxes, eigen models, pose tables and the silhouette model from a capture with 3D joints.

        See ``limbtorch.training`` (``fit_detector``) for the steps.
        """
        from limbtorch.capture import Capture
        from limbtorch.training import fit_detector

        if not isinstance(capture, Capture):
            raise TypeError(f"capture: expected a Capture (Capture.open(folder)), got {type(capture).__name__}")
        if config is not None and not isinstance(config, DetectorConfig):
            raise TypeError(f"config: expected a DetectorConfig (DetectorConfig(**values)), got "
                            f"{type(config).__name__}")

        return fit_detector(capture, frames, config or DetectorConfig(), progress=progress)

    def with_background(self, background: BackgroundModel) -> Detector:
        """The same detector with another silhouette model (same cameras, new scene)."""
        if not isinstance(background, BackgroundModel):
            raise TypeError(f"background: expected a BackgroundModel, got {type(background).__name__}")
        if background.num_views != self.rig.num_views or background.image_size != self.rig.max_image_size:
            raise ValueError(f"background: expected {self.rig.num_views} views of {self.rig.max_image_size}, got "
                             f"{background.num_views} of {background.image_size}")
        return Detector(self.config, self.rig, background.to(self.rig.device), self.models)

    def to(self, device: torch.device | str | None = None) -> Detector:
        """The detector on another device (float32 models, float64 cameras stay as they are)."""
        bg = self.background.to(device) if self.background is not None else None
        return Detector(self.config, self.rig.to(device), bg, self.models.to(device))

    @property
    def limbs(self) -> tuple[str, ...]:
        """Limb names, in proposal order."""
        return self.config.limbs

    # ------------------------------------------------------------------ detection
    def propose(self, frames: Tensor, masks: Tensor | None = None, *,
                generator: torch.Generator | None = None) -> Proposals:
        """Scored 3D proposals for every limb in every frame.

        Args:
            frames: (V, 3, H, W) or (B, V, 3, H, W) uint8 RGB (e.g. ``capture.frames(i)``), padded to the rig's
                largest image.
            masks: optional (B, V, H, W) bool silhouettes from elsewhere (then no background model is needed).
            generator: randomness of the carving search; default: a fresh generator seeded with
                ``config.seed``, so the same call (same frames, same batch) gives the same proposals.

        Returns:
            ``Proposals`` (B, L, K) sorted by log ratio; a frame without foreground gives valid all False.
        """
        frames, masks = self._check_inputs(frames, masks)
        gen = as_generator(self.config.seed if generator is None else generator, frames.device)
        if frames.shape[0] == 0:
            return self._no_proposals()
        step = self.config.frames_per_batch
        parts = [self._propose_batch(frames[i : i + step], None if masks is None else masks[i : i + step], gen)
                 for i in range(0, frames.shape[0], step)]
        return Proposals(self.limbs, *(torch.cat([getattr(p, f) for p in parts]) for f in
                                       ("position", "axis", "rotation", "log_ratio", "train_index", "valid")))

    def _no_proposals(self) -> Proposals:
        """Proposals of an empty batch (B = 0)."""
        n_limbs, k = len(self.limbs), min(self.config.top_k, self.config.max_candidates)
        col = dict(dtype=self.rig.dtype, device=self.rig.device)
        scores = dict(dtype=self.models.appearance[0].mean.dtype, device=self.rig.device)
        return Proposals(self.limbs, torch.zeros(0, n_limbs, k, 3, **col), torch.zeros(0, n_limbs, k, 3, **col),
                         torch.zeros(0, n_limbs, k, 3, 3, **col), torch.zeros(0, n_limbs, k, **scores),
                         torch.zeros(0, n_limbs, k, dtype=torch.int64, device=self.rig.device),
                         torch.zeros(0, n_limbs, k, dtype=torch.bool, device=self.rig.device))

    def _propose_batch(self, frames: Tensor, masks: Tensor | None, gen: torch.Generator) -> Proposals:
        images = to_float_images(frames, grey=self.config.grey)  # (B, V, C, H, W)
        if masks is None:
            masks = self.background.foreground(frames, prior_fg=self.config.fg_prior)  # type: ignore[union-attr]
        points, valid = self._candidates(masks, gen)  # (B, L, N, 3), (B, L, N)
        scores, views = self._score_points(images, points, valid)  # (B, L, N), (V, B, L, N, D / V)
        k = min(self.config.top_k, scores.shape[-1])
        top, idx = scores.topk(k, dim=-1)  # (B, L, K)
        points, views = _take(points, idx), _take_views(views, idx)  # (B, L, K, 3), (V, B, L, K, D / V)
        if self.config.refine_top > 0:
            points, top, views = self._refine(images, points, top, views)
        return self._with_pose(points, top, views)

    def _candidates(self, masks: Tensor, gen: torch.Generator) -> tuple[Tensor, Tensor]:
        """The carving search, then a uniform random subset of at most ``max_candidates`` of its valid points per
        frame and limb: points (B, L, N, 3) and valid (B, L, N), the valid ones first (N = max_candidates)."""
        group, found = _search_compact(masks, self.rig, self.models.boxes, self.config.n_rays, self.config.step_m,
                                       gen, self._ray_table())
        b, n_limbs = masks.shape[0], len(self.limbs)
        return pick_compact(group, found, b * n_limbs, self.config.max_candidates, gen, shape=(b, n_limbs))

    def _ray_table(self) -> RayTable:
        """Back-projected rays of every pixel of every view, computed once per detector (the search reuses them)."""
        if self._rays is None:
            self._rays = ray_table(self.rig)
        return self._rays

    def _score_points(self, images: Tensor, points: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """Log ratios (B, L, N) (-inf where not valid) and crop vectors (V, B, L, N, D / V) of candidate points."""
        b, n_limbs, n = valid.shape
        extents = self.models.extents.repeat_interleave(n, 0)  # (L*N, 2)
        views, inside = crop_views(images, self.rig, points.reshape(b, n_limbs * n, 3), extents,
                                   self.config.crop_size_px, chunk_points=self.config.chunk_points)
        views = views.reshape(views.shape[0], b, n_limbs, n, -1)  # (V, B, L, N, D / V)
        ratio = self.models.ratio.log_ratio_views(views)  # (B, L, N)
        ok = valid & inside.reshape(b, n_limbs, n) & torch.isfinite(ratio)
        return torch.where(ok, ratio, ratio.new_tensor(-math.inf)), views

    def _refine(self, images: Tensor, points: Tensor, scores: Tensor, views: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Best of a 3x3x3 grid of offsets (step/3 apart) around each of the first ``refine_top`` points; points,
        scores and crop vectors (V, B, L, K, D / V) of the result, sorted by score."""
        b, n_limbs, _, _ = points.shape
        r = min(self.config.refine_top, points.shape[2])
        s = torch.tensor([-1.0, 0.0, 1.0], device=points.device, dtype=points.dtype) * self.config.step_m / 3
        offsets = torch.stack(torch.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3)  # (27, 3)
        grid = (points[:, :, :r, None] + offsets).reshape(b, n_limbs, -1, 3)  # (B, L, R*27, 3)
        alive = torch.isfinite(scores[:, :, :r])[..., None].expand(-1, -1, -1, offsets.shape[0])  # (B, L, R, 27)
        grid_scores, grid_views = self._score_points(images, grid, alive.reshape(b, n_limbs, -1))
        best, arg = grid_scores.reshape(b, n_limbs, r, -1).max(-1)  # (B, L, R)
        pick = arg + torch.arange(r, device=arg.device) * offsets.shape[0]  # (B, L, R) into the R*27 grid points
        best = torch.where(torch.isfinite(scores[:, :, :r]), best, scores[:, :, :r])
        points = torch.cat([_take(grid, pick), points[:, :, r:]], 2)
        views = torch.cat([_take_views(grid_views, pick), views[:, :, :, r:]], 3)
        scores = torch.cat([best, scores[:, :, r:]], 2)
        order = scores.argsort(dim=-1, descending=True)  # (B, L, K)
        return _take(points, order), torch.gather(scores, 2, order), _take_views(views, order)

    def _with_pose(self, points: Tensor, scores: Tensor, views: Tensor) -> Proposals:
        """Proposals of scored points and their crop vectors (V, B, L, K, D / V): nearest training pose per
        point, per limb."""
        vectors = views.permute(1, 2, 3, 0, 4).flatten(3)  # (B, L, K, D)
        valid = torch.isfinite(scores)
        axes, rotations, positions, index = [], [], [], []
        for i, (model, table) in enumerate(zip(self.models.appearance, self.models.poses, strict=True)):
            m = nearest_pose(model.coefficients(vectors[:, i]), table)  # (B, K) - one lookup per limb model
            axes.append(table.axis[m])
            rotations.append(table.rotation[m])
            positions.append(points[:, i] + table.offset[m].to(points))
            index.append(torch.where(valid[:, i], table.frame[m], torch.full_like(m, -1)))
        return Proposals(self.limbs, torch.stack(positions, 1), torch.stack(axes, 1).to(points),
                         torch.stack(rotations, 1).to(points), scores, torch.stack(index, 1), valid)

    def score(self, frames: Tensor, limb_name: str, positions: Tensor) -> Tensor:
        """Log likelihood ratio of limb hypotheses at arbitrary 3D positions (the tracker's local evidence).

        Args:
            frames: (B, V, 3, H, W) uint8 (or (V, 3, H, W)).
            limb_name: one of ``self.limbs``.
            positions: (B, N, 3) limb centres, world frame, metres.

        Returns:
            (B, N) log ratio, -inf where a position falls outside some view.
        """
        frames, _ = self._check_inputs(frames, None, need_background=False)
        if limb_name not in self.limbs:
            raise ValueError(f"limb_name: unknown limb {limb_name!r}; expected one of {self.limbs}")
        check_shape(positions, f"{frames.shape[0]} N 3", "positions")
        if positions.shape[0] == 0 or positions.shape[1] == 0:
            return positions.new_zeros(positions.shape[:2], dtype=torch.float32)
        i = self.limbs.index(limb_name)
        images = to_float_images(frames, grey=self.config.grey)
        pts = positions.to(self.rig.dtype)
        vectors, inside = crop_vectors(images, self.rig, pts, tuple(self.models.extents[i].tolist()),
                                       self.config.crop_size_px, chunk_points=self.config.chunk_points)
        ratio = (self.models.appearance[i].log_likelihood(vectors)
                 - self.models.background[i].log_likelihood(vectors))  # (B, N)
        return torch.where(inside, ratio, ratio.new_tensor(-math.inf))

    def _check_inputs(self, frames: Tensor, masks: Tensor | None, *, need_background: bool = True
                      ) -> tuple[Tensor, Tensor | None]:
        check_tensor(frames, "frames")
        if frames.dim() == 4:
            frames = frames[None]
        h, w = self.rig.max_image_size
        check_shape(frames, f"B {self.rig.num_views} 3 {h} {w}", "frames")
        if frames.dtype != torch.uint8 and not frames.is_floating_point():
            raise TypeError(f"frames: expected uint8 (or float in [0, 1]), got {frames.dtype}")
        check_unit_range(frames, "frames")  # NaN or 0-255 floats would give silent nonsense
        if masks is not None:
            check_shape(masks, f"{frames.shape[0]} {self.rig.num_views} {h} {w}", "masks")
            if masks.dtype != torch.bool:
                raise TypeError(f"masks: expected dtype torch.bool, got {masks.dtype}")
        elif need_background and self.background is None:
            raise ValueError("masks: this detector has no background model (its capture had no background "
                             "frames); pass masks= or use det.with_background(BackgroundModel.fit(...))")
        return frames.to(self.rig.device), None if masks is None else masks.to(self.rig.device)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> None:
        """Write one .safetensors file: all tensors, with config, limb names and versions in its metadata."""
        from limbtorch.io.model import save_detector

        save_detector(self, path)

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str | None = None) -> Detector:
        """Read a file written by ``save``; ValueError naming the path for foreign, truncated or newer files."""
        from limbtorch.io.model import load_detector

        return load_detector(path, device=device)

    def with_config(self, **changes: Any) -> Detector:
        """The same fitted detector with run-time settings changed (``RUN_TIME_FIELDS``: n_rays, step_m,
        max_candidates, top_k, refine_top, fg_prior, frames_per_batch, chunk_points, seed); the others are
        fixed by fitting (ValueError)."""
        fixed = sorted(set(changes) - set(RUN_TIME_FIELDS))
        if fixed:
            raise ValueError(f"{', '.join(fixed)}: fixed when the detector was fitted (fit again to change them); "
                             f"with_config changes {', '.join(RUN_TIME_FIELDS)}")
        return Detector(replace(self.config, **changes), self.rig, self.background, self.models)

    def __repr__(self) -> str:
        m = [f"{n}:{a.num_components}/{b.num_components}" for n, a, b in
             zip(self.limbs, self.models.appearance, self.models.background, strict=True)]
        return f"Detector(views={self.rig.num_views}, limbs(M limb/bg)=[{', '.join(m)}])"


def _as_int(value: Any, name: str) -> int:
    """An integer argument as int (numpy integers too); TypeError for bools, floats and the rest."""
    if not isinstance(value, bool):
        try:
            return operator.index(value)
        except TypeError:
            pass
    raise TypeError(f"{name}: expected an int, got {type(value).__name__} {value!r}")


RUN_TIME_FIELDS = ("n_rays", "step_m", "max_candidates", "top_k", "refine_top", "fg_prior", "frames_per_batch",
                   "chunk_points", "seed")  # DetectorConfig fields that with_config may change


def pick_valid(points: Tensor, valid: Tensor, k: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """A uniform random subset of at most ``k`` valid candidates per frame and limb, as fixed-size tensors.

    Args:
        points: (B, L, N, 3) candidates; valid: (B, L, N) bool.
        k: subset size (min(k, N) kept).
        generator: source of the random keys (on the points' device).

    Returns:
        points (B, L, k', 3) and valid (B, L, k'): the valid ones first, k' = min(k, N).
    """
    keys = torch.rand(valid.shape, generator=generator, device=valid.device).masked_fill(~valid, -1.0)
    top, idx = keys.topk(min(k, keys.shape[-1]), dim=-1)  # (B, L, k')
    return torch.gather(points, 2, idx[..., None].expand(-1, -1, -1, 3)), top >= 0


def pick_compact(group: Tensor, points: Tensor, n_groups: int, k: int, generator: torch.Generator, *,
                 shape: tuple[int, ...] | None = None) -> tuple[Tensor, Tensor]:
    """``pick_valid`` for candidates given as a list: a uniform random subset of at most ``k`` points per group.

    Args:
        group: (M,) int64 group of each point, in [0, n_groups); points: (M, 3).
        n_groups: G; k: subset size per group.
        generator: source of the random keys (on the points' device).
        shape: optional shape to give the G groups (e.g. (B, L)).

    Returns:
        points (*shape, k, 3) and valid (*shape, k), the valid ones first.
    """
    key = torch.randint(0, 1 << 40, group.shape, generator=generator, device=group.device)
    order = (group * (1 << 40) + key).argsort(stable=True)  # by group, at random within each
    group = group[order]
    counts = torch.bincount(group, minlength=n_groups)  # (G,)
    rank = torch.arange(group.numel(), device=group.device) - (counts.cumsum(0) - counts)[group]
    keep = rank < k
    out = points.new_zeros(n_groups, k, 3)
    valid = torch.zeros(n_groups, k, dtype=torch.bool, device=points.device)
    out[group[keep], rank[keep]] = points[order[keep]]
    valid[group[keep], rank[keep]] = True
    shape = (n_groups,) if shape is None else shape
    return out.reshape(*shape, k, 3), valid.reshape(*shape, k)


def _take(points: Tensor, idx: Tensor) -> Tensor:
    """points (B, L, N, 3) at idx (B, L, K) -> (B, L, K, 3)."""
    return torch.gather(points, 2, idx[..., None].expand(-1, -1, -1, points.shape[-1]))


def _take_views(views: Tensor, idx: Tensor) -> Tensor:
    """Crop vectors (V, B, L, N, D / V) at idx (B, L, K) -> (V, B, L, K, D / V)."""
    return torch.gather(views, 3, idx[None, ..., None].expand(views.shape[0], -1, -1, -1, views.shape[-1]))

