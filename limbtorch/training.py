"""Fitting a detector from a capture with 3D joints (Bhatia et al. 2004, Sec. 3 "Training").

1. Limb boxes: the span of each limb's training centres, grown by a margin (the paper's world-fixed search); and,
   for the person-relative search, the person located in every training frame from its silhouettes
   (``limbtorch.person``) and each limb's region relative to them.
2. Limb crops at the true limb centres of every training frame (frames where a limb's joints are missing are
   skipped for that limb), one multi-view vector each (with ``config.silhouette_channel``, each view's crop also
   holds the silhouette's crop: the same silhouettes as step 3).
3. Background crops: silhouette-consistent candidates of the same carving search (so the background model sees
   what detection will show it), kept where they lie clear of the limb's surface; the silhouettes are the
   capture's background model's, or given (``masks=``: a segmenter's); without any, random box points clear of
   the limb.
4. Eigen models of both, twice: of the multi-view composite (the paper's; the pose table holds each training crop's
   coefficients with its true pose) and of single-view crops pooled over the cameras (``appearance="views"``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import torch
from torch import Tensor
from tqdm.auto import tqdm

from limbtorch._check import check_non_negative, check_shape, check_tensor
from limbtorch.body import JOINT_NAMES, LimbPoses, limb, limb_endpoints, limb_poses
from limbtorch.cameras import CameraRig
from limbtorch.capture import Capture, frame_indices
from limbtorch.carving import RayTable, pick_valid, ray_table, sample_candidates
from limbtorch.crops import crop_vectors, crop_views, to_float_images
from limbtorch.eigen import EigenModel
from limbtorch.models import DetectorConfig, LimbModels
from limbtorch.person import PersonLocation, PersonSearch, fit_person_search, locate_person
from limbtorch.pose import PoseTable, ray_frames
from limbtorch.silhouette import BackgroundModel

__all__ = ["Silhouettes", "check_joint_units", "fit_background", "fit_limb_boxes", "fit_limb_models", "person_volume",
           "segment_distance", "up_axis_of"]

_BACKGROUND_RAY_SHARE = 10  # background candidates come from n_rays / this rays per frame (S of them are kept)
_VOLUME_REACH_M = 4.0  # the person is looked for at most this far across the floor from the training joints
_VOLUME_FLOOR_M, _VOLUME_HEAD_M = 0.3, 0.5  # and this far below and above them

def fit_limb_boxes(centres: Tensor, margin_m: float) -> Tensor:
    """(L, 2, 3) boxes spanning (T, L, 3) limb centres (NaN ignored), grown by ``margin_m``; ValueError for a limb
    seen in no frame."""
    check_shape(centres, "T L 3", "centres")
    check_non_negative(margin_m, "margin_m", "a non-negative finite distance")
    finite = torch.isfinite(centres).all(-1, keepdim=True)  # (T, L, 1)
    unseen = (~finite[..., 0]).all(0).nonzero()[:, 0].tolist()  # every limb also when T = 0
    if unseen:
        raise ValueError(f"centres: limbs {unseen} have no finite centre in any frame (their joints are missing)")
    lo = torch.where(finite, centres, centres.new_tensor(math.inf)).amin(0)
    hi = torch.where(finite, centres, centres.new_tensor(-math.inf)).amax(0)
    return torch.stack([lo - margin_m, hi + margin_m], 1)


def segment_distance(points: Tensor, ends: Tensor) -> Tensor:
    """Distance of (*, N, 3) points to the segments (*, 2, 3) [proximal, distal], metres: (*, N)."""
    a, b = ends[..., None, 0, :], ends[..., None, 1, :]  # (*, 1, 3)
    ab = b - a
    s = ((points - a) * ab).sum(-1) / ab.square().sum(-1).clamp_min(1e-12)
    return (points - (a + s.clamp(0, 1)[..., None] * ab)).norm(dim=-1)


Silhouettes = Callable[[list[int], Tensor], Tensor]  # (frame indices, frames (B, V, 3, H, W)) -> (B, V, H, W)


def fit_limb_models(capture: Capture | Sequence[Capture], frames: range | list[int] | Sequence | None,
                    config: DetectorConfig, *, progress: bool = True, masks: Tensor | Silhouettes | None = None
                    ) -> tuple[BackgroundModel | None, LimbModels]:
    """Fit the silhouette model and every limb's models on ``frames`` of ``capture`` (all frames when None).

    Several captures (other subjects, sessions, rigs of the same camera count) pool their training examples: one
    eigen model pair per limb over all of them, one pose table, one person-relative search; each capture's own
    silhouette model gives its silhouettes. The silhouette model returned is the first capture's (the detector
    runs on its cameras; ``Detector.with_rig`` moves it).

    Args:
        capture: a capture with joints, or a list of them.
        frames: the training frames (all when None); with several captures, None or one entry per capture (None,
            a range or a list of frame indices).
        masks: silhouettes of the training frames from elsewhere (a segmenter), so that the background models
            see the carving search's candidates as detection will: a (T, V, H, W) bool tensor, row t for
            ``frames[t]``, or a callable (frame indices, frames (B, V, 3, H, W) uint8) -> (B, V, H, W) bool (with
            ``search="person"`` it is called twice per batch of frames: to locate the person, then for the crops).
            Default: the capture's background model's silhouettes; without either, background crops come from
            random points of the limb boxes. One capture only.

    Returns:
        the background model (None when the capture has no background frames) and the ``LimbModels`` of
        ``config.limbs`` (what ``Detector(config, capture.rig, background, models)`` runs). A pose table's
        ``frame`` is the training frame's index in the captures' frames one after another (capture 0's, then
        capture 1's ...).
    """
    captures = [capture] if isinstance(capture, Capture) else list(capture)
    if not captures or not all(isinstance(c, Capture) for c in captures):
        raise TypeError("capture: expected a Capture or a non-empty list of them")
    if len(captures) > 1 and masks is not None:
        raise ValueError("masks: given for one capture only; with several captures each uses its own background")
    if frames is None:
        per_frames = [None] * len(captures)
    elif isinstance(capture, Capture):
        per_frames = [frames]
    else:
        if isinstance(frames, range) or len(frames) != len(captures):
            raise ValueError(f"frames: with a list of {len(captures)} captures, expected None or one entry per "
                             "capture")
        per_frames = list(frames)
    views = {c.rig.num_views for c in captures}
    if len(views) > 1:
        raise ValueError(f"capture: the captures have {sorted(views)} cameras; pooled training needs one count (the "
                         "composite appearance concatenates V views)")
    rig = captures[0].rig
    parts = [_Part.of(c, f, config) for c, f in zip(captures, per_frames, strict=True)]
    centres = torch.cat([p.poses.centre.to(rig.device) for p in parts])
    lengths = torch.cat([p.poses.length.to(rig.device) for p in parts])
    boxes = fit_limb_boxes(centres, config.box_margin_m).to(rig.device)
    extents = _crop_extents(lengths, config)
    backgrounds = [fit_background(c, config) for c in captures]
    gen = torch.Generator(device=rig.device).manual_seed(config.seed)
    silhouettes = []
    for i, (part, bg) in enumerate(zip(parts, backgrounds, strict=True)):
        given = _given_masks(masks, part.frames, part.capture.rig) if i == 0 else None
        silhouettes.append(given if given is not None else _model_masks(bg, config))
    needs = [why for why, on in (("search='person' locates the person from them", config.search == "person"),
                                 ("silhouette_channel=True crops them", config.silhouette_channel)) if on]
    if needs and any(s is None for s in silhouettes):
        off = ", ".join(f for f, on in (("search='world'", config.search == "person"),
                                         ("silhouette_channel=False", config.silhouette_channel)) if on)
        raise ValueError(f"capture: this capture has no background frames, and the training frames' silhouettes are "
                         f"needed ({'; '.join(needs)}); pass masks= (a segmenter's silhouettes) or fit with "
                         f"DetectorConfig({off})")
    search, frame_boxes = None, [boxes] * len(parts)
    if config.search == "person":
        search, frame_boxes = _fit_search(parts, silhouettes, config, progress)
    vectors = [_training_vectors(p.capture, p.frames, p.poses.centre, p.ends, fb, extents, sil, config, gen,
                                 progress) for p, fb, sil in zip(parts, frame_boxes, silhouettes, strict=True)]
    limb_vectors = torch.cat([v[0] for v in vectors])  # (T, L, D) over the captures
    bg_vectors = torch.cat([v[1] for v in vectors])
    turned = torch.cat([v[2] for v in vectors])  # (T, A, L', V, D / V) the turned limbs' (``_turned_views``)
    offsets = torch.tensor([0] + [len(p.capture) for p in parts[:-1]]).cumsum(0).tolist()
    frame_index = torch.cat([torch.tensor(p.frames) + o for p, o in zip(parts, offsets, strict=True)]).to(rig.device)
    axis = torch.cat([p.poses.axis for p in parts])
    rotation = torch.cat([p.poses.rotation for p in parts])
    appearance, bg_models, tables, view_models, view_bg, view_tables = [], [], [], [], [], []
    n_views = rig.num_views
    for i, name in enumerate(config.limbs):
        x, keep = limb_vectors[:, i], limb_vectors[:, i].isfinite().all(-1)
        if int(keep.sum()) < 2:
            raise ValueError(f"frames: limb {name!r} has fewer than 2 training frames with its joints in view")
        model = EigenModel.fit(x[keep], explained_variance=config.explained_variance)
        bg = bg_vectors[:, i].reshape(-1, x.shape[-1])
        bg = bg[bg.isfinite().all(-1)]
        if bg.shape[0] < 2:
            raise ValueError(f"capture: too few background samples for limb {name!r}; widen n_rays or frames")
        bg_models.append(EigenModel.fit(bg, explained_variance=config.explained_variance))
        appearance.append(model)
        # The view-relative pair: every training camera's crop is a sample of the same single-view model (and,
        # for the turned parts, every turned crop).
        singles = x[keep].reshape(-1, x.shape[-1] // n_views)
        if name in config.turned_limbs:
            more = turned[:, :, config.turned_limbs.index(name)].reshape(-1, singles.shape[-1])
            singles = torch.cat([singles, more[more.isfinite().all(-1)]])
        view_models.append(EigenModel.fit(singles, explained_variance=config.explained_variance))
        view_bg.append(EigenModel.fit(bg.reshape(-1, x.shape[-1] // n_views),
                                      explained_variance=config.explained_variance))
        tables.append(PoseTable(model.coefficients(x[keep]), axis[keep, i].float(), rotation[keep, i].float(),
                                torch.zeros_like(axis[keep, i]).float(), frame_index[keep]))
        pieces, start = [], 0
        for p in parts:  # each capture's crops seen along its own cameras' lines of sight
            own = keep[start : start + len(p.frames)]
            pieces.append(_view_pose_table(view_models[-1], x[start : start + len(p.frames)][own],
                                           p.poses.centre[own, i], p.poses.rotation[own, i],
                                           frame_index[start : start + len(p.frames)][own], p.capture.rig))
            start += len(p.frames)
        view_tables.append(PoseTable(*(torch.cat([getattr(t, f) for t in pieces]) for f in
                                       ("coefficients", "axis", "rotation", "offset", "frame"))))
    length = torch.nanmedian(lengths, dim=0).values.float()  # (L,)
    return backgrounds[0], LimbModels(boxes, extents, tuple(appearance), tuple(bg_models), tuple(tables), search,
                                      tuple(view_models), tuple(view_bg), length, tuple(view_tables))


@dataclass(frozen=True)
class _Part:
    """One capture's training frames: their joints (T, J, 3) in ``JOINT_NAMES`` order, poses (their centres the
    crop points: off the limb centres by ``config.crop_offsets``) and limb ends."""

    capture: Capture
    frames: list[int]
    joints: Tensor
    poses: LimbPoses
    ends: Tensor

    @classmethod
    def of(cls, capture: Capture, frames: range | list[int] | None, config: DetectorConfig) -> _Part:
        if capture.joints is None:
            raise ValueError("capture: fitting needs 3D joints (capture.joints is None)")
        frames = list(range(len(capture))) if frames is None else frame_indices(frames, len(capture), "frames")
        if len(frames) < 2:
            raise ValueError(f"frames: expected at least 2 training frames, got {len(frames)}")
        rig = capture.rig
        order = [capture.joint_names.index(n) if n in capture.joint_names else -1 for n in JOINT_NAMES]
        if min(order) < 0:
            missing = [n for n, i in zip(JOINT_NAMES, order, strict=True) if i < 0]
            raise ValueError(f"capture: joints lack {missing}")
        joints = capture.joints[frames][:, order].to(rig.dtype)  # (T, J, 3)
        check_joint_units(joints, rig)
        poses = limb_poses(joints, config.limbs)
        if any(config.crop_offsets):  # the crops are taken off-centre (config.crop_shift): at the crop points
            share = torch.tensor(config.crop_offsets, dtype=poses.centre.dtype, device=poses.centre.device)
            poses = replace(poses, centre=poses.centre + (share * poses.length)[..., None] * poses.axis)
        return cls(capture, frames, joints, poses, limb_endpoints(joints, config.limbs))


def _view_pose_table(view_model: EigenModel, x: Tensor, centre: Tensor, rotation: Tensor, frames: Tensor,
                     rig: CameraRig) -> PoseTable:
    """One limb's single-view pose table from its M training vectors x (M, D) (V views of D / V each): per
    (example, view) the view model's coefficients and the limb's rotation relative to that view's line of sight;
    ``frame`` the training frame, ``offset`` zero."""
    m, v = x.shape[0], rig.num_views
    coefficients = view_model.coefficients(x.reshape(m * v, -1))  # (M V, J)
    sight = ray_frames(rig.centers, rig.R, centre.to(rig.dtype))  # (M, V, 3, 3) frame -> world
    relative = (sight.transpose(-1, -2) @ rotation.to(rig.dtype)[:, None]).reshape(m * v, 3, 3).float()
    return PoseTable(coefficients, relative[..., 2].contiguous(), relative, torch.zeros_like(relative[..., 2]),
                     frames.repeat_interleave(v))


_HEIGHT_M = (0.8, 2.5)  # a standing person's head-top-to-ankle extent, metres
_UNITS = (("millimetres", 1000.0), ("centimetres", 100.0), ("inches", 1 / 0.0254))


def check_joint_units(joints: Tensor, rig: CameraRig) -> None:
    """Refuse joints in the wrong unit before any work: the person's median height (head top above the ankles)
    must be 0.8-2.5 m and the cameras' median distance to the pelvis 0.3-100 m. The error names the likely unit
    (a studio in millimetres would otherwise make search boxes kilometres across)."""
    heights = _rise(joints).norm(dim=-1)
    heights = heights[torch.isfinite(heights)]
    if heights.numel() == 0:
        return  # no frame shows head and ankles: the limbs' own checks report what is missing
    height = float(heights.median())
    if not _HEIGHT_M[0] <= height <= _HEIGHT_M[1]:
        likely = [name for name, scale in _UNITS if _HEIGHT_M[0] <= height / scale <= _HEIGHT_M[1]]
        hint = f"they look like {likely[0]} (divide by {dict(_UNITS)[likely[0]]:g})" if likely else \
            "check their unit and scale"
        raise ValueError(f"capture: joints: the person is {height:.4g} units tall (head top above the ankles), not "
                         f"{_HEIGHT_M[0]}-{_HEIGHT_M[1]} m; joints must be metres: {hint}, or open the capture with "
                         "the right units")
    pelvis = joints[:, JOINT_NAMES.index("pelvis")]
    pelvis = pelvis[torch.isfinite(pelvis).all(-1)]
    if pelvis.numel():
        distance = float((rig.centers.to(pelvis)[None] - pelvis[:, None]).norm(dim=-1).median())
        if not 0.3 <= distance <= 100.0:
            raise ValueError(f"capture: the cameras are {distance:.4g} m from the person (median); the joints are "
                             "metres, so the calibration's translations are probably in another unit (open the "
                             "capture with units='mm' or 'cm')")


def _fit_search(parts: list[_Part], silhouettes: list[Silhouettes], config: DetectorConfig, progress: bool
                ) -> tuple[PersonSearch, list[Tensor]]:
    """The person-relative search: the person located in every training frame of every capture (a first pass over
    the frames' silhouettes), each limb's region the span of its centres' offsets from them; and each capture's
    (T, L, 2, 3) search boxes of its training frames (where the background candidates are drawn). The search
    volume is the first capture's, grown to hold the others'."""
    ups = {up_axis_of(p.joints) for p in parts}
    if len(ups) > 1:
        raise ValueError(f"capture: the captures' joints point up along different axes {sorted(ups)}")
    up = ups.pop()
    device = parts[0].capture.rig.device
    volumes = torch.stack([person_volume(p.capture.rig, p.joints, up).to(device) for p in parts])  # (C, 2, 3)
    volume = torch.stack([volumes[:, 0].amin(0), volumes[:, 1].amax(0)])
    located = []
    step = config.frames_per_batch
    for part, sil in zip(parts, silhouettes, strict=True):
        rig = part.capture.rig
        for start in tqdm(range(0, len(part.frames), step), desc="fit: person", disable=not progress, unit="batch"):
            idx = part.frames[start : start + step]
            masks = sil(idx, part.capture.frames(idx).to(rig.device))
            located.append(locate_person(masks, rig, volume, voxel_m=config.person_voxel_m, up_axis=up,
                                         min_views=config.views_needed(rig.num_views)))
    where = PersonLocation(*(torch.cat([getattr(w, f) for w in located]) for f in PersonLocation.__dataclass_fields__))
    centres = torch.cat([p.poses.centre.to(device) for p in parts])
    search = fit_person_search(centres, where, volume, up, config.box_margin_m)
    boxes, start = [], 0
    for part in parts:
        n = len(part.frames)
        boxes.append(search.boxes(PersonLocation(*(getattr(where, f)[start : start + n]
                                                   for f in PersonLocation.__dataclass_fields__))))
        start += n
    return search, boxes


def _rise(joints: Tensor) -> Tensor:
    """(T, 3) from the ankles' midpoint to the head top of (T, J, 3) joints in ``JOINT_NAMES`` order (NaN where
    missing)."""
    head = joints[:, JOINT_NAMES.index("head_top")]
    return head - joints[:, [JOINT_NAMES.index("left_ankle"), JOINT_NAMES.index("right_ankle")]].mean(1)


def up_axis_of(joints: Tensor) -> int:
    """The world axis that points up (0, 1 or 2), from (T, J, 3) joints in ``JOINT_NAMES`` order: the axis of the
    mean direction from the ankles to the head top (either sign: only the axis matters to the search)."""
    rise = _rise(joints)
    rise = rise[torch.isfinite(rise).all(-1)]  # (T', 3)
    if rise.shape[0] == 0:
        raise ValueError("capture: no training frame has the head top and both ankles (the up axis is unknown)")
    return int(rise.mean(0).abs().argmax())


def person_volume(rig: CameraRig, joints: Tensor, up_axis: int) -> Tensor:
    """(2, 3) the box a person is looked for in: across the floor the span of the camera centres and of the training
    joints (the cameras surround the capture area), at most ``_VOLUME_REACH_M`` from the joints; along the up axis
    the joints' span grown by ``_VOLUME_FLOOR_M`` below and ``_VOLUME_HEAD_M`` above (a world with the up axis
    pointing down swaps the two)."""
    seen = joints.reshape(-1, 3).to(device=rig.device, dtype=rig.dtype)
    seen = seen[torch.isfinite(seen).all(-1)]
    lo, hi = seen.amin(0), seen.amax(0)
    cams = rig.centers.to(rig.dtype)
    box_lo = torch.maximum(torch.minimum(lo, cams.amin(0)), lo - _VOLUME_REACH_M)
    box_hi = torch.minimum(torch.maximum(hi, cams.amax(0)), hi + _VOLUME_REACH_M)
    rise = float((joints[:, JOINT_NAMES.index("head_top"), up_axis]
                  - joints[:, JOINT_NAMES.index("pelvis"), up_axis]).nanmean())
    below, above = (_VOLUME_FLOOR_M, _VOLUME_HEAD_M) if rise >= 0 else (_VOLUME_HEAD_M, _VOLUME_FLOOR_M)
    box_lo[up_axis], box_hi[up_axis] = lo[up_axis] - below, hi[up_axis] + above
    return torch.stack([box_lo, box_hi])


def fit_background(capture: Capture, config: DetectorConfig) -> BackgroundModel | None:
    """The silhouette model of a capture's cameras, as ``fit`` makes it: per-pixel mixtures of
    ``config.background_components`` Gaussians by float32 EM (half the time of float64, ample for [0, 1]) on
    ``config.background_fit_frames`` of its background frames, evenly spread; None without background frames."""
    if not capture.has_background:
        return None
    frames_bg = capture.background(max_frames=config.background_fit_frames).to(capture.rig.device)
    return BackgroundModel.fit(frames_bg, components=min(config.background_components, len(frames_bg)),
                               dtype=torch.float32)


def _crop_extents(length: Tensor, config: DetectorConfig) -> Tensor:
    """(L, 2) square crop extents: crop_scale x the median training length (at least twice the radius)."""
    median = torch.nanmedian(length, dim=0).values  # (L,)
    sides = [config.crop_scale * max(float(m), 2 * max(limb(n).radius_proximal_m, limb(n).radius_distal_m))
             for n, m in zip(config.limbs, median, strict=True)]
    return length.new_tensor(sides)[:, None].expand(-1, 2).float().contiguous()


def _training_vectors(capture: Capture, frames: list[int], centres: Tensor, ends: Tensor, boxes: Tensor,
                      extents: Tensor, silhouettes: Silhouettes | None, config: DetectorConfig,
                      gen: torch.Generator, progress: bool) -> tuple[Tensor, Tensor, Tensor]:
    """Limb vectors (T, L, D) (NaN rows: skipped), background vectors (T, L, S, D) (NaN rows: none) and the turned
    single-view crops of the turned limbs (T, A, L', V, D / V) (``_turned_views``); background candidates in ``boxes``:
    (L, 2, 3) world boxes, or (T, L, 2, 3) each training frame's search boxes."""
    rig, size, n_limbs = capture.rig, config.crop_size_px, len(config.limbs)
    rays = ray_table(rig) if silhouettes is not None else None
    limb_out, bg_out, turned_out = [], [], []
    step = config.frames_per_batch
    for start in tqdm(range(0, len(frames), step), desc="fit: crops", disable=not progress, unit="batch"):
        idx = frames[start : start + step]
        raw = capture.frames(idx).to(rig.device)  # (B, V, 3, H, W)
        images = to_float_images(raw, grey=config.grey)
        masks = None if silhouettes is None else silhouettes(idx, raw)  # (B, V, H, W)
        shape = masks if config.silhouette_channel else None  # the crops' silhouette channel
        c = centres[start : start + step].to(rig.device)  # (B, L, 3)
        ok = torch.isfinite(c).all(-1)  # (B, L)
        at = torch.nan_to_num(c).to(rig.dtype)
        vec, inside = crop_vectors(images, rig, at, extents, size, silhouettes=shape)  # (B, L, D)
        limb_out.append(vec.masked_fill(~(ok & inside)[..., None], math.nan))
        turned_out.append(_turned_views(images, rig, at, ok & inside, extents, config, shape))
        frame_boxes = boxes if boxes.dim() == 3 else boxes[start : start + step]  # (L or B, L, 2, 3)
        points, valid = _background_points(raw, rig, frame_boxes, ends[start : start + step].to(rig.device), masks,
                                           config, gen, rays)  # (B, L, S, 3), (B, L, S)
        b, _, s, _ = points.shape
        bg_vec, bg_inside = crop_vectors(images, rig, points.reshape(b, -1, 3).to(rig.dtype),
                                         extents.repeat_interleave(s, 0), size, chunk_points=config.chunk_points,
                                         silhouettes=shape)
        keep = (valid.reshape(b, -1) & bg_inside)[..., None]
        bg_out.append(bg_vec.masked_fill(~keep, math.nan).reshape(b, n_limbs, s, -1))
    return torch.cat(limb_out), torch.cat(bg_out), torch.cat(turned_out)


def _turned_views(images: Tensor, rig: CameraRig, centres: Tensor, ok: Tensor, extents: Tensor,
                  config: DetectorConfig, silhouettes: Tensor | None) -> Tensor:
    """(B, A, L', V, D / V) each view's crop of the L' ``config.turned_limbs`` at ``centres`` (B, L, 3), its lattice
    turned by each of the A ``config.train_turns_deg``; NaN where ``ok`` (B, L) is False (the limb's unturned vector
    is skipped too)."""
    b, v = centres.shape[0], rig.num_views
    cols = [config.limbs.index(name) for name in config.turned_limbs]
    if not cols or not config.train_turns_deg:
        d = (images.shape[2] + (silhouettes is not None)) * math.prod(config.crop_size_px)
        return images.new_zeros(b, len(config.train_turns_deg), len(cols), v, d)
    at, size = centres[:, cols], extents[cols]
    turned = [crop_views(images, rig, at, size, config.crop_size_px, silhouettes=silhouettes,
                         angle_deg=angle)[0].permute(1, 2, 0, 3) for angle in config.train_turns_deg]
    return torch.stack(turned, 1).masked_fill(~ok[:, None, cols, None, None], math.nan)


def _background_points(raw: Tensor, rig: CameraRig, boxes: Tensor, ends: Tensor, masks: Tensor | None,
                       config: DetectorConfig, gen: torch.Generator, rays: RayTable | None
                       ) -> tuple[Tensor, Tensor]:
    """Up to S = background_per_frame non-limb points per frame and limb: (B, L, S, 3) and valid (B, L, S); from
    the carving search in ``boxes`` ((L, 2, 3), or (B, L, 2, 3) per frame) on ``masks`` (B, V, H, W), or random
    points of the (L, 2, 3) boxes without them."""
    b, n_limbs = raw.shape[0], boxes.shape[-3]
    if masks is not None:
        n_rays = max(config.n_rays // _BACKGROUND_RAY_SHARE, 1)  # a few points per frame are kept: fewer rays do
        cand = sample_candidates(masks, rig, boxes, n_rays, config.step_m, gen, rays=rays,
                                 min_views=config.views_needed(rig.num_views))
        points, valid = cand.points, cand.valid  # (B, L, N, 3), (B, L, N)
    else:
        n = config.n_rays * 4
        u = torch.rand(b, n_limbs, n, 3, generator=gen, device=boxes.device, dtype=boxes.dtype)
        points = boxes[:, 0, None] + u * (boxes[:, 1] - boxes[:, 0])[:, None]
        valid = torch.ones(b, n_limbs, n, dtype=torch.bool, device=boxes.device)
    radius = boxes.new_tensor([max(limb(n).radius_proximal_m, limb(n).radius_distal_m) for n in config.limbs])
    clear = segment_distance(points, ends.to(points)) > (radius + config.background_clearance_m)[:, None]
    ok = valid & clear & torch.isfinite(ends).flatten(-2).all(-1)[..., None]
    return pick_valid(points, ok, config.background_per_frame, gen)


def _model_masks(background: BackgroundModel | None, config: DetectorConfig) -> Silhouettes | None:
    """The background model's silhouettes as a ``Silhouettes`` callable (None without a model)."""
    if background is None:
        return None
    return lambda index, raw: background.foreground(raw, prior_fg=config.fg_prior)


def _given_masks(masks: Tensor | Silhouettes | None, frames: list[int], rig: CameraRig) -> Silhouettes | None:
    """``fit_limb_models``'s ``masks`` argument, checked, as a ``Silhouettes`` callable that checks its output."""
    if masks is None:
        return None
    h, w = rig.max_image_size
    if isinstance(masks, Tensor):
        check_shape(masks, f"{len(frames)} {rig.num_views} {h} {w}", "masks")
        if masks.dtype != torch.bool:
            raise TypeError(f"masks: expected dtype torch.bool, got {masks.dtype}")
        row = {f: i for i, f in enumerate(frames)}
        return lambda index, raw: masks[[row[f] for f in index]].to(rig.device)
    if not callable(masks):
        raise TypeError(f"masks: expected a (T, V, H, W) bool tensor or a callable (frame indices, frames) -> masks, "
                        f"got {type(masks).__name__}")

    def checked(index: list[int], raw: Tensor) -> Tensor:
        out = masks(index, raw)
        check_tensor(out, "masks")
        check_shape(out, f"{len(index)} {rig.num_views} {h} {w}", "masks")
        if out.dtype != torch.bool:
            raise TypeError(f"masks: expected the callable to return dtype torch.bool, got {out.dtype}")
        return out.to(rig.device)

    return checked
