"""``Detector``: a thin composer of the public stages.

``propose``: silhouettes (``silhouette``) -> candidates (``carving.sample_candidates``) -> scores
(``scoring.score_points``) -> the best, refined (``scoring.select_top``, ``scoring.refine_points``) -> the
nearest training pose (``pose.view_proposals``, or ``pose.composite_proposals``) -> each limb's segment on the
silhouettes (``scoring.off_silhouette``), limbs that meet at a joint ranked together (``scoring.joint_first``), the
twins apart again (``scoring.apart_twins``) -> ``Proposals``. Fitting is ``training.fit_limb_models``; model files
are ``io.model``.
"""

from __future__ import annotations

import math
from dataclasses import replace
from functools import cached_property
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from limbtorch._check import as_generator, check_shape, check_tensor, check_unit_range
from limbtorch._scoring import score_unchecked
from limbtorch.body import elbow_pairs, joint_pairs, twin_pairs
from limbtorch.cameras import CameraRig
from limbtorch.capture import Capture
from limbtorch.carving import (
    Hull,
    RayTable,
    VoxelTable,
    frame_keys,
    lattice_box,
    ray_table,
    sample_candidates,
    table_bytes,
    visual_hull,
)
from limbtorch.crops import crop_vectors, to_float_images
from limbtorch.eigen import log_likelihood_ratio
from limbtorch.io.model import load_model, save_model
from limbtorch.models import RUN_TIME_FIELDS, DetectorConfig, LimbModels
from limbtorch.person import PersonLocation
from limbtorch.pose import composite_proposals, person_left, ray_frames, view_proposals
from limbtorch.proposals import Proposals
from limbtorch.scoring import (
    OCCLUSION_CLEARANCE_M,
    apart_twins,
    clear_of,
    joint_first,
    keep_sides,
    off_silhouette,
    refine_points,
    rule_out,
    select_top,
    sort_by_score,
    support_first,
)
from limbtorch.silhouette import BackgroundModel
from limbtorch.training import Silhouettes, fit_limb_models

_PERSON_TABLE_BYTES = 2 ** 28  # the person search's voxel table is built up to this size (4 views, 0.1 m: 3 MB)
_SIDE_MARGIN_M = 0.05  # config.sides="facing": a limb's candidate this far on the person's other side is dropped
_SIDE_NEIGHBOURS = 20  # ... the person's left: the mean left axis of the head crop's nearest training crops per view
# ... summed over the views, where they agree this well (mean resultant length) for each part the rule places. The
# arms hang about 0.2 m beside the body and swing about as far ahead: a facing some 50 degrees off still tells their
# side. A calf lies 0.1 m beside its leg's axis and swings up to 0.3 m ahead of it: it needs ~18 degrees, and the
# head, the rule's reference, turns into a curve (22 degrees off the shoulders on the figure-eight walk, median), so
# the legs are placed only where the views agree closely. The values were picked among 0.5 / 0.7 / 0.8 / 0.9 on the
# generalisation benchmark.
_SIDE_AGREEMENT = {"upper_arm": 0.5, "lower_arm": 0.5, "thigh": 0.9, "calf": 0.9}

__all__ = ["Detector"]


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
        if config.appearance == "views" and models.view_ratio is None:
            raise ValueError("config: appearance='views' needs single-view models, and these models have none (fitted "
                             "by an older limbtorch); use appearance='composite' or fit again")
        if config.search == "person" and models.search is None:
            raise ValueError("config: search='person' needs person-relative regions, and these models were fitted "
                             "for the world boxes only; use search='world' or fit with search='person'")
        per_view = config.crop_size_px[0] * config.crop_size_px[1] * (config.image_channels
                                                                       + config.silhouette_channel)
        views = models.training_views()
        if models.appearance[0].dim != (views or rig.num_views) * per_view:
            raise ValueError(f"config: its crops ({config.crop_size_px} samples, grey={config.grey}, "
                             f"silhouette_channel={config.silhouette_channel}) give {per_view} values per view, and "
                             f"the models were fitted on {models.appearance[0].dim // (views or rig.num_views)}; "
                             "the config must be the one they were fitted with")
        if config.appearance == "composite" and views not in (None, rig.num_views):
            raise ValueError(f"config: appearance='composite' scores the training cameras' crops in their order "
                             f"({views} views), and this rig has {rig.num_views}; use "
                             "appearance='views' on other cameras")
        self.config = config
        self.rig = rig
        self.background = background
        self.models = models
        self._rays: RayTable | None = None  # built by ray_table() on first use
        self._sides: tuple[Tensor, Tensor] | None = None  # built by _side_rule() on first use

    # ------------------------------------------------------------------ building
    @classmethod
    def fit(cls, capture: Capture | list[Capture], frames: range | list[int] | list | None = None,
            config: DetectorConfig | None = None, *, progress: bool = True,
            masks: Tensor | Silhouettes | None = None) -> Detector:
        """Learn boxes, eigen models, pose tables and the silhouette model from a capture with 3D joints, or from
        several (``[capture_a, capture_b]``, ``frames=[frames_a, frames_b]`` or None: other subjects, sessions or
        rigs of the same camera count, pooled; the detector runs on the first one's cameras, ``with_rig`` moves it).

        ``masks``: silhouettes of the training frames from elsewhere (``training.fit_limb_models``), a
        (T, V, H, W) bool tensor (row t for the t-th training frame) or a callable (frame indices, frames) ->
        masks. See ``limbtorch.training`` (``fit_limb_models``) for the steps.
        """
        first = capture[0] if isinstance(capture, (list, tuple)) and capture else capture
        if not isinstance(first, Capture):
            raise TypeError(f"capture: expected a Capture (Capture.open(folder)) or a list of them, got "
                            f"{type(capture).__name__}")
        if config is not None and not isinstance(config, DetectorConfig):
            raise TypeError(f"config: expected a DetectorConfig (DetectorConfig(**values)), got "
                            f"{type(config).__name__}")

        config = config or DetectorConfig()
        background, models = fit_limb_models(capture, frames, config, progress=progress, masks=masks)
        return cls(config, first.rig, background, models)

    def with_background(self, background: BackgroundModel) -> Detector:
        """The same detector with another silhouette model (same cameras, new scene)."""
        if not isinstance(background, BackgroundModel):
            raise TypeError(f"background: expected a BackgroundModel, got {type(background).__name__}")
        if background.num_views != self.rig.num_views or background.image_size != self.rig.max_image_size:
            raise ValueError(f"background: expected {self.rig.num_views} views of {self.rig.max_image_size}, got "
                             f"{background.num_views} of {background.image_size}")
        return Detector(self.config, self.rig, background.to(self.rig.device), self.models)

    def with_rig(self, rig: CameraRig, background: BackgroundModel | None = None) -> Detector:
        """The same limb models on other cameras (count, positions, lenses, image sizes), in the same world frame
        and units: the view-relative models (``appearance="views"``: single-view crops, poses relative to the line
        of sight, regions relative to the person) are tied to no camera. ``background``: the new cameras' silhouette
        model (``BackgroundModel.fit`` on their empty-scene frames); without one, ``propose`` needs ``masks=``.

        ValueError for ``appearance="composite"`` (the paper's composite concatenates the training cameras' crops in
        their order; it cannot score other cameras) and for models without single-view models or pose tables
        (fitted by an older limbtorch)."""
        if not isinstance(rig, CameraRig):
            raise TypeError(f"rig: expected a CameraRig, got {type(rig).__name__}")
        if background is not None and not isinstance(background, BackgroundModel):
            raise TypeError(f"background: expected a BackgroundModel or None, got {type(background).__name__}")
        if self.config.appearance != "views":
            raise ValueError("rig: appearance='composite' is tied to the training cameras and their order (the "
                             "paper's multi-view composite); only appearance='views' proposes on other cameras")
        if self.models.view_pose_bank is None:
            raise ValueError("rig: these models have no single-view pose tables (fitted by an older limbtorch); fit "
                             "again to propose on other cameras")
        rig = rig.to(self.rig.device, self.rig.dtype)
        return Detector(self.config, rig, None if background is None else background.to(rig.device), self.models)

    def to(self, device: torch.device | str | None = None) -> Detector:
        """The detector on another device (float32 models, float64 cameras stay as they are)."""
        bg = self.background.to(device) if self.background is not None else None
        return Detector(self.config, self.rig.to(device), bg, self.models.to(device))

    @property
    def limbs(self) -> tuple[str, ...]:
        """Limb names, in proposal order."""
        return self.config.limbs

    @property
    def limb_lengths(self) -> Tensor:
        """(L,) each limb's median training length, proximal to distal joint, metres (with a proposal's centre
        and axis, its end points). Models saved before lengths were kept: the crop side over ``crop_scale``, the
        same median unless a limb's crop was widened to twice its radius."""
        if self.models.length is not None:
            return self.models.length
        return self.models.extents[:, 0] / self.config.crop_scale

    # ------------------------------------------------------------------ detection
    def propose(self, frames: Tensor, masks: Tensor | None = None, *,
                generator: torch.Generator | None = None) -> Proposals:
        """Scored 3D proposals for every limb in every frame.

        Args:
            frames: (V, 3, H, W) or (B, V, 3, H, W) uint8 RGB (e.g. ``capture.frames(i)``), padded to the rig's
                largest image.
            masks: optional (B, V, H, W) bool silhouettes from elsewhere (then no background model is needed).
            generator: randomness of the carving search. Default: each frame's own counter-based stream, keyed by
                ``config.seed`` and the frame's pixels (``carving.frame_keys``), so a frame gets the same
                proposals whatever it is batched with (alone, in a chunk, resumed, on another worker). A
                ``torch.Generator``: one stream for the whole call (proposals then depend on the batch).

        Returns:
            ``Proposals`` (B, L, K) sorted by log ratio; a frame without foreground gives valid all False.
        """
        frames, masks = self._check_inputs(frames, masks)
        gen = None if generator is None else as_generator(generator, frames.device)
        if frames.shape[0] == 0:
            return self._no_proposals()
        step = self.config.frames_per_batch
        return Proposals.cat([self._propose_batch(frames[i : i + step], None if masks is None else masks[i : i + step],
                                                  gen) for i in range(0, frames.shape[0], step)])

    def _no_proposals(self) -> Proposals:
        """Proposals of an empty batch (B = 0)."""
        n_limbs, k = len(self.limbs), min(self.config.top_k, self.config.max_candidates)
        col = dict(dtype=self.rig.dtype, device=self.rig.device)
        scores = dict(dtype=self.models.appearance[0].mean.dtype, device=self.rig.device)
        return Proposals(self.limbs, torch.zeros(0, n_limbs, k, 3, **col), torch.zeros(0, n_limbs, k, 3, **col),
                         torch.zeros(0, n_limbs, k, 3, 3, **col), torch.zeros(0, n_limbs, k, **scores),
                         torch.zeros(0, n_limbs, k, dtype=torch.int64, device=self.rig.device),
                         torch.zeros(0, n_limbs, k, dtype=torch.bool, device=self.rig.device))

    def _propose_batch(self, frames: Tensor, masks: Tensor | None, gen: torch.Generator | None) -> Proposals:
        cfg = self.config
        images = to_float_images(frames, grey=cfg.grey)  # (B, V, C, H, W)
        masks = self._foreground(frames, masks)
        boxes, where = self._search_boxes(masks)  # (L or B, L, 2, 3), the person in each frame (person search)
        found = None if where is None else where.found  # (B,)
        draws = frame_keys(frames, cfg.seed) if gen is None else gen  # per-frame streams by default
        needed = cfg.views_needed(self.rig.num_views)
        cand = sample_candidates(masks, self.rig, boxes, cfg.n_rays, cfg.step_m, draws, rays=self.ray_table(),
                                 max_candidates=cfg.max_candidates, min_views=needed)  # (B, L, N)
        if found is not None:  # a frame where nobody was found has no candidates
            cand = replace(cand, valid=cand.valid & found[:, None, None])
        # With k of V views a candidate may fall outside some image: it is scored on the images it falls in. A
        # view whose silhouette misses it still shows it, so silhouettes choose the candidates, not the views.
        missing = needed is not None and needed < self.rig.num_views
        occluders = self._occluders(masks, boxes, found) if cfg.occlusion else None
        crops = dict(crop_size_px=cfg.crop_size_px, chunk_points=cfg.chunk_points, in_image=missing,
                     occluders=occluders, appearance=cfg.appearance,
                     silhouettes=masks if cfg.silhouette_channel else None)
        # scoring.score_points without its checks (as in score_limbs): the float images are made here from frames
        # checked once (``_check_inputs``); its range check, a read-back, would only repeat that one
        scores, views = score_unchecked(images, self.rig, self.models, cand.points, cand.valid,
                                        **crops)  # (B, L, N), (V, B, L, N, D / V)
        if cfg.sides == "facing" and "head" in self.limbs:
            scores = self._on_their_side(cand.points, scores, views)
        if cfg.off_axis and where is not None:
            scores = self._off_axis(cand.points, scores, where)
        points, scores, views = select_top(cand.points, scores, views, cfg.top_k)  # (B, L, K, ...)
        if cfg.refine_top > 0:
            points, scores, views = sort_by_score(points, scores, views, key=self._ranked(points, scores))
            points, scores, views = refine_points(images, self.rig, self.models, points, scores, views,
                                                  step_m=cfg.step_m, count=cfg.refine_top, **crops)
        points, scores, views = sort_by_score(points, self._ranked(points, scores), views)
        return self._posed_rules(self._with_pose(points, scores, views), masks)

    def _ranked(self, points: Tensor, scores: Tensor) -> Tensor:
        """The ranking scores of proposals (B, L, K, 3) with log ratios (B, L, K): each limb's best-supported place
        first (``config.support_m``, on the log ratios), then the twins kept apart (``config.apart_m``), then each
        upper arm's best clear of its lower arm's (``config.elbow_deg``)."""
        cfg = self.config
        if cfg.support_m is not None:
            scores = support_first(points, scores, cfg.support_m, cfg.support_temperature)
        if cfg.apart_m is not None and self._twin_pairs:
            scores = apart_twins(points, scores, self._twin_pairs, cfg.apart_m)
        if cfg.elbow_deg is not None and self._elbow_pairs:
            scores = clear_of(points, scores, self._elbow_pairs)
        return scores

    def _posed_rules(self, proposals: Proposals, masks: Tensor) -> Proposals:
        """The rules that need each proposal's pose, on its centre and axis, and the proposals ranked again:
        ``config.silhouette_cost`` (its limb's segment on the (B, V, H, W) silhouettes ``masks``,
        ``scoring.off_silhouette``), ``config.joint_sigma_m`` (each two limbs meeting at a joint placing it
        together, ``scoring.joint_first``), then ``config.apart_m``'s twins apart again on what they left."""
        cfg, scores = self.config, proposals.log_ratio
        if cfg.silhouette_cost is not None:
            scores = off_silhouette(proposals.position, proposals.axis, scores, masks, self.rig,
                                    self.limb_lengths / 2, cfg.silhouette_cost)
        if cfg.joint_sigma_m is not None and self._joint_pairs:
            scores = joint_first(proposals.position, proposals.axis, scores, self._joint_pairs, cfg.joint_sigma_m)
        if scores is not proposals.log_ratio and cfg.apart_m is not None and self._twin_pairs:
            scores = apart_twins(proposals.position, scores, self._twin_pairs, cfg.apart_m)
        return proposals if scores is proposals.log_ratio else proposals.ranked_by(scores)

    @cached_property
    def _twin_pairs(self) -> list[tuple[int, int]]:
        """``config.apart_m``'s pairs (``body.twin_pairs``: each left limb with its right twin)."""
        return twin_pairs(self.limbs)

    @cached_property
    def _joint_pairs(self) -> list[tuple[int, int, float, float]]:
        """``config.joint_sigma_m``'s pairs (``body.joint_pairs`` of the training lengths, read back once)."""
        return joint_pairs(self.limbs, self.limb_lengths.tolist())  # type: ignore[arg-type]

    @cached_property
    def _elbow_pairs(self) -> list[tuple[int, int, float]]:
        """``config.elbow_deg``'s pairs (``body.elbow_pairs`` of the training lengths, read from the device once)."""
        return elbow_pairs(self.limbs, self.limb_lengths.tolist(), self.config.elbow_deg)  # type: ignore[arg-type]

    def _on_their_side(self, points: Tensor, scores: Tensor, views: Tensor) -> Tensor:
        """``config.sides="facing"``: scores (B, L, N) with -inf for a left limb's candidates more than
        ``_SIDE_MARGIN_M`` on the person's right and a right limb's on the left (``scoring.keep_sides``). The
        person's left is the head's best candidate's, through it, as the views that see it agree
        (``pose.person_left``, ``_SIDE_NEIGHBOURS`` nearest training crops each); a limb is placed where that
        agreement reaches its part's ``_SIDE_AGREEMENT`` (the arms 0.5, the legs 0.9, other limbs never). A frame
        without it (no head in view, a stray head candidate, views split) and a limb with no candidate left on its
        side keep their scores. Models without single-view pose tables keep them all."""
        if self.models.view_pose_bank is None:
            return scores
        h = self.limbs.index("head")
        best = scores[:, h].argmax(-1)  # (B,)
        b = torch.arange(scores.shape[0], device=scores.device)
        centre = points[b, h, best]  # (B, 3)
        seen = self.rig.project(centre[:, None])[2][..., 0]  # (B, V): the views whose image holds it
        left, agreement = person_left(self.models.view_appearance[h].coefficients(views[:, b, h, best]),
                                      self.models.view_poses[h], ray_frames(self.rig.centers, self.rig.R, centre),
                                      seen, _SIDE_NEIGHBOURS)
        agreement = torch.where(torch.isfinite(scores[b, h, best]), agreement, 0.0)  # no head, no left
        side, needed = self._side_rule()
        return keep_sides(points, scores, centre=centre, left=left.to(points), agreement=agreement, side=side,
                          needed=needed, margin_m=_SIDE_MARGIN_M)

    def _side_rule(self) -> tuple[Tensor, Tensor]:
        """Each limb's side (L,) (+1 left, -1 right, 0 neither) and the agreement (L,) its placing needs (inf:
        never), in the rig's dtype (the agreement's) and on its device, built once."""
        if self._sides is None:
            side = [1.0 if n.startswith("left_") else -1.0 if n.startswith("right_") else 0.0 for n in self.limbs]
            needed = [next((a for part, a in _SIDE_AGREEMENT.items() if n.endswith(part)), math.inf)
                      for n in self.limbs]
            col = dict(dtype=self.rig.dtype, device=self.rig.device)
            self._sides = (torch.tensor(side, **col), torch.tensor(needed, **col))
        return self._sides

    def _off_axis(self, points: Tensor, scores: Tensor, where: PersonLocation) -> Tensor:
        """``config.off_axis``: scores (B, L, N) with -inf for a limb's candidates nearer the person's vertical axis
        than its learned clearance (``PersonSearch.off_axis``); a limb with no candidate left keeps its scores. It
        rules on the candidates: the refinement after it may move a kept one by up to ``step_m`` / 3 per axis."""
        return rule_out(scores, ~self.models.search.off_axis(points, where))  # type: ignore[union-attr]

    def search_boxes(self, frames: Tensor, masks: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Where ``propose`` searches for each limb: (B, L, 2, 3) boxes [min_xyz, max_xyz], world frame, metres,
        and (B,) bool, whether a person was found (``config.search="person"``: each limb's region about the person
        located in that frame; "world": the fitted boxes in every frame, found True). Arguments as ``propose``."""
        frames, masks = self._check_inputs(frames, masks)
        masks = self._foreground(frames, masks)
        boxes, where = self._search_boxes(masks)
        if where is None:
            return boxes.expand(masks.shape[0], -1, -1, -1), torch.ones(masks.shape[0], dtype=torch.bool,
                                                                         device=boxes.device)
        return boxes, where.found

    def _search_boxes(self, masks: Tensor) -> tuple[Tensor, PersonLocation | None]:
        """The search boxes of (B, V, H, W) silhouettes: (B, L, 2, 3) and the person located in each frame for the
        person-relative search, the world boxes (L, 2, 3) and None for the paper's."""
        if self.config.search == "world":
            return self.models.boxes, None
        search = self.models.search
        where = search.locate(masks, self.rig, self.config.person_voxel_m,  # type: ignore[union-attr]
                              self.config.views_needed(self.rig.num_views), table=self._person_table)
        return search.boxes(where), where  # type: ignore[union-attr]

    @cached_property
    def _person_table(self) -> VoxelTable | None:
        """The person search's hull as a lookup (``PersonSearch.table``), built once per detector; None where the
        table could pass ``_PERSON_TABLE_BYTES`` (the coarse-to-fine hull then, the same voxels)."""
        search, voxel_m = self.models.search, self.config.person_voxel_m
        if table_bytes(self.rig, search.volume, voxel_m) > _PERSON_TABLE_BYTES:  # type: ignore[union-attr]
            return None
        return search.table(self.rig, voxel_m, self.config.views_needed(self.rig.num_views))  # type: ignore

    def _occluders(self, masks: Tensor, boxes: Tensor, found: Tensor | None) -> Hull:
        """The person's hull in the batch's search boxes (L or B, L, 2, 3; those of frames with a person, ``found``),
        grown by the occlusion clearance, at half ``person_voxel_m`` on the world lattice (what
        ``config.occlusion`` reasons with). Its extent follows the batch: a frame's hidden views can differ where a
        line of sight leaves its own boxes."""
        flat = (boxes if found is None or boxes.dim() == 3 else boxes[found]).reshape(-1, 2, 3)  # not the empty ones
        if flat.shape[0] == 0:
            flat = boxes.reshape(-1, 2, 3)
        voxel = self.config.person_voxel_m / 2
        grown = flat + flat.new_tensor([-OCCLUSION_CLEARANCE_M, OCCLUSION_CLEARANCE_M])[:, None]
        return visual_hull(masks, self.rig, lattice_box(grown, voxel), voxel,
                           min_views=self.config.views_needed(self.rig.num_views))

    def ray_table(self) -> RayTable:
        """Back-projected rays of every pixel of every view, built once per detector (the search reuses them)."""
        if self._rays is None:
            self._rays = ray_table(self.rig)
        return self._rays

    def _with_pose(self, points: Tensor, scores: Tensor, views: Tensor) -> Proposals:
        """Proposals of scored points (B, L, K, 3) and their crop vectors (V, B, L, K, D / V): the nearest
        training pose of each point's limb (``appearance="views"``: from every view, ``pose.view_proposals``)."""
        models = self.models
        if self.config.appearance == "views" and models.view_pose_bank is not None:
            posed = view_proposals(self.limbs, points, scores, models.view_bank.coefficients(views),  # type: ignore
                                   models.view_pose_bank, self.rig.centers, self.rig.R)
        else:
            vectors = views.permute(1, 2, 3, 0, 4).flatten(3)  # (B, L, K, D)
            posed = composite_proposals(self.limbs, points, scores, models.bank.coefficients(vectors),
                                        models.pose_bank)
        if self._crop_shift_m is None:
            return posed
        # the crops were taken off-centre (config.crop_shift): back to the limb's centre, against its pose axis
        return replace(posed, position=self._crop_points(posed.position, -posed.axis))

    @cached_property
    def _crop_shift_m(self) -> Tensor | None:
        """(L,) where each limb's crops are taken, metres along its axis from its centre (``config.crop_offsets``
        times its median training length); None when every crop is centred."""
        if not any(self.config.crop_offsets):
            return None
        share = torch.tensor(self.config.crop_offsets, dtype=self.rig.dtype, device=self.rig.device)
        return share * self.limb_lengths.to(share)

    def _crop_points(self, positions: Tensor, axis: Tensor | None, limb: int | None = None) -> Tensor:
        """Where hypotheses with unit axes (the same shape) are scored: their centres moved by ``_crop_shift_m``
        along their axes (the centres themselves where the crops are centred). positions: (B, L, N, 3) of every limb,
        or with ``limb`` (B, N, 3) of that one."""
        shift = self._crop_shift_m
        if shift is None or (limb is not None and not self.config.crop_offsets[limb]):
            return positions
        if axis is None:
            raise ValueError(f"axis: this detector takes the crops of {self.config.shifted_parts} off the limbs' "
                             f"centres (crop_shift {self.config.crop_shift}): pass each hypothesis' unit axis, shaped "
                             f"like positions {tuple(positions.shape)}")
        check_shape(axis, " ".join(map(str, positions.shape)), "axis")
        shift = shift[:, None, None] if limb is None else shift[limb]
        return torch.addcmul(positions, shift.to(positions), axis.to(positions))

    def score_limbs(self, frames: Tensor, positions: Tensor, masks: Tensor | None = None, *,
                    axis: Tensor | None = None) -> Tensor:
        """Every limb's log likelihood ratio at its own 3D positions, in one batched call (a tracker's local
        evidence; ``score`` is the one-limb form).

        Args:
            frames: (B, V, 3, H, W) uint8 (or (V, 3, H, W)); float in [0, 1] also accepted.
            positions: (B, L, N, 3) limb centres, world frame, metres, L = ``len(self.limbs)`` in their order.
            masks: optional (B, V, H, W) bool silhouettes of the frames, for ``config.silhouette_channel`` (default:
                the background model's, as ``propose`` makes them); the other detectors do not read them.
            axis: (B, L, N, 3) each hypothesis' unit axis (proximal -> distal), needed when ``config.crop_shift``
                takes the crops off the centres (they are scored where the training crops were taken); else unused.

        Returns:
            (B, L, N) log ratio (float32), -inf where a position falls outside some view.
        """
        frames, masks = self._check_inputs(frames, masks, need_background=self.config.silhouette_channel)
        check_tensor(positions, "positions")
        check_shape(positions, f"{frames.shape[0]} {len(self.limbs)} N 3", "positions")
        if positions.numel() == 0:
            return torch.zeros(positions.shape[:-1], dtype=torch.float32, device=self.rig.device)
        images = to_float_images(frames, grey=self.config.grey)
        points = self._crop_points(positions.to(device=self.rig.device, dtype=self.rig.dtype), axis)
        return score_unchecked(images, self.rig, self.models, points, None, crop_size_px=self.config.crop_size_px,
                               chunk_points=self.config.chunk_points, appearance=self.config.appearance,
                               silhouettes=self._silhouettes(frames, masks))[0]  # score_points unchecked, as in propose

    def score(self, frames: Tensor, limb_name: str, positions: Tensor, masks: Tensor | None = None, *,
              axis: Tensor | None = None) -> Tensor:
        """Log likelihood ratio of limb hypotheses at arbitrary 3D positions (the tracker's local evidence).

        Args:
            frames: (B, V, 3, H, W) uint8 (or (V, 3, H, W)).
            limb_name: one of ``self.limbs``.
            positions: (B, N, 3) limb centres, world frame, metres.
            masks: optional silhouettes, as in ``score_limbs``.
            axis: (B, N, 3) unit axes, as in ``score_limbs``.

        Returns:
            (B, N) log ratio, -inf where a position falls outside some view.
        """
        frames, masks = self._check_inputs(frames, masks, need_background=self.config.silhouette_channel)
        if limb_name not in self.limbs:
            raise ValueError(f"limb_name: unknown limb {limb_name!r}; expected one of {self.limbs}")
        check_shape(positions, f"{frames.shape[0]} N 3", "positions")
        if positions.shape[0] == 0 or positions.shape[1] == 0:
            return positions.new_zeros(positions.shape[:2], dtype=torch.float32)
        i = self.limbs.index(limb_name)
        images = to_float_images(frames, grey=self.config.grey)
        pts = self._crop_points(positions.to(self.rig.dtype), axis, i)
        vectors, inside = crop_vectors(images, self.rig, pts, tuple(self.models.extents[i].tolist()),
                                       self.config.crop_size_px, chunk_points=self.config.chunk_points,
                                       silhouettes=self._silhouettes(frames, masks))
        if self.config.appearance == "views":  # each view's crop by the single-view pair, summed over the views
            per_view = vectors.unflatten(-1, (self.rig.num_views, -1))  # (B, N, V, D / V)
            ratio = log_likelihood_ratio(per_view, self.models.view_appearance[i],  # type: ignore[index]
                                         self.models.view_background[i]).sum(-1)  # type: ignore[index]
        else:
            ratio = log_likelihood_ratio(vectors, self.models.appearance[i], self.models.background[i])  # (B, N)
        return torch.where(inside, ratio, ratio.new_tensor(-math.inf))

    def _foreground(self, frames: Tensor, masks: Tensor | None) -> Tensor:
        """The silhouettes of (B, V, 3, H, W) frames: ``masks`` when given, else the background model's."""
        if masks is not None:
            return masks
        return self.background.foreground(frames, prior_fg=self.config.fg_prior)  # type: ignore[union-attr]

    def _silhouettes(self, frames: Tensor, masks: Tensor | None) -> Tensor | None:
        """The silhouettes the crops hold (``config.silhouette_channel``; else None)."""
        return self._foreground(frames, masks) if self.config.silhouette_channel else None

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
        save_model(path, self.config, self.rig, self.background, self.models)

    @classmethod
    def load(cls, path: str | Path, device: torch.device | str | None = None) -> Detector:
        """Read a file written by ``save``; ValueError naming the path for foreign, truncated or newer files."""
        return cls(*load_model(path, device=device))

    def with_config(self, **changes: Any) -> Detector:
        """The same fitted detector with run-time settings changed (``RUN_TIME_FIELDS``: appearance, search, sides,
        apart_m, elbow_deg, silhouette_cost, joint_sigma_m, support_m, support_temperature, off_axis, n_rays, step_m,
        max_candidates, min_views, occlusion, top_k, refine_top, fg_prior, frames_per_batch, chunk_points, seed); the
        others are fixed by fitting (ValueError)."""
        fixed = sorted(set(changes) - set(RUN_TIME_FIELDS))
        if fixed:
            raise ValueError(f"{', '.join(fixed)}: fixed when the detector was fitted (fit again to change them); "
                             f"with_config changes {', '.join(RUN_TIME_FIELDS)}")
        return Detector(replace(self.config, **changes), self.rig, self.background, self.models)

    def __repr__(self) -> str:
        m = [f"{n}:{a.num_components}/{b.num_components}" for n, a, b in
             zip(self.limbs, self.models.appearance, self.models.background, strict=True)]
        return f"Detector(views={self.rig.num_views}, limbs(M limb/bg)=[{', '.join(m)}])"
