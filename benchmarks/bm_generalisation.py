"""Generalisation of the detector beyond its home protocol, on the built-in capture (4 views at 640x480):

- G-place: subject 0, fit on frames 0-99 (half a lap of the circle walk), propose on 110-210 every 2nd frame
  (the other half: the person elsewhere in the room, seen from other sides);
- G-silhouette: the default protocol (fit 0-499, propose 500-599) with degraded silhouettes: ``arms_view0``,
  the pixels of both arms (upper, lower arms and hands: the renderer's part labels) removed from view 0's
  masks; ``eroded30``, holes: a random 30 % of every view's 16 x 16 pixel tiles cleared (seeded per batch);
- the default protocol, unchanged (the masks the detector's background model gives);
- G-rig: the default protocol's model (4 cameras) proposing on the same subject and walk seen by 6 other cameras
  (another ring radius, height and azimuth; ``runner.detector_for``: the view-relative models moved to them with a
  silhouette model fitted on their own background frames), with issue 15's targets;
- G-subjects: subjects 0, 1 and 2 (frames 0-499 each) pooled in one fit, proposing on subject 3 (500-599);
- G-motion: the default protocol's model proposing on the same subject and cameras driven by real motion capture
  (``walk_figure8.bvh``: a figure-eight walk), on the frames whose whole person lies inside every view (the true
  silhouette touches no image border), with the peer beside it in the same run: MediaPipe Pose per view plus
  triangulation (``benchmarks.peer_mediapipe``; ``peer_*`` figures, skipped with the reason when mediapipe is
  absent) and its milliseconds per 4-view frame;
each G-silhouette case at the defaults (``min_views="auto"``: 3 of the 4 views, each candidate scored on the views
whose image it falls in) and with every view required (``_every_view``, the paper's rule).

Every case runs the defaults: person-relative search, view-relative appearance and pose, crops of the image alone,
left limbs kept on the person's left, twins (left and right calf, upper arm, lower arm) kept 0.1 m apart, each
limb's best-supported place first (``support_m``), each upper arm's best clear of its lower arm's (``elbow_deg``),
each proposal's whole limb segment on the silhouettes (``silhouette_cost``), upper and lower arm ranked together
where their proposals place the elbow (``joint_sigma_m``)
(``g_place_composite``: the paper's multi-view composite appearance; ``g_place_world``: the paper's world boxes and
composite, every view required, no left/right rule, twins not kept apart, no support, elbow, segment or joint
rule: the paper's detector; ``_together``: twins not kept apart, ``apart_m=None``; ``_bent``: no elbow rule,
``elbow_deg=None``; ``_centres``: only the centres on the silhouettes, ``silhouette_cost=None``; ``_unjoined``: no
joint rule, ``joint_sigma_m=None``;
``g_place_occlusion``: views in which a candidate is hidden behind the person's hull left out;
``g_place_sides_any``: no left/right rule; ``_silhouette_channel``: crops that also hold the silhouette's, a channel
after the image's) and reports, per limb, top-25 recall within 100 mm and the best proposal's median error, strict
and left/right-tolerant (``_lr``), the median error of the nearest of the 25 (``_nearest_mm``, strict: how close the
proposal set comes, for a tracker that weighs them all; no target), the share of the test limb centres inside the
search regions (each frame's own boxes) and the cost of finding the person (``locate_ms_per_frame``: the coarse
hull, looked up in the detector's voxel table as ``propose`` does, on the detector's silhouettes, 4-frame batches,
median of 5 runs; 0 for the world boxes). Targets (issue): G-place tolerant top-25 >= 90 % head and calves, >= 75 %
each arm; tolerant best median <= 60 mm head and calves, <= 100 mm arms; G-silhouette: every limb's top-25 recall
within 5 points of the clean run.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch

import limbtorch as lt
from benchmarks import peer_mediapipe
from benchmarks._detector_setup import capture, fitted_detector
from benchmarks.harness import Metric
from limbtorch.body import JOINT_NAMES, LIMB_NAMES, limb_poses
from limbtorch.metrics import LimbScores, evaluate_capture

__all__ = ["cases"]

_GROUP = "generalisation"
_BATCH = 4  # frames per search-box call (the detector's frames_per_batch)
_TILE_PX = 16  # the eroded30 case clears tiles of this side
_RULES = ("apart_m", "elbow_deg", "silhouette_cost", "joint_sigma_m", "support_m")  # the ranking rules (run-time)
_FIGURE8 = Path(__file__).resolve().parents[2] / "shared" / "data" / "mocap" / "walk_figure8.bvh"
_FIGURE8_FRAMES = 220  # the file's 8.9 s at 25 fps
_CROP_SHIFT = 0.25  # the lower arms' crops a quarter of their length toward the wrist (DetectorConfig.crop_shift)
_ARMS = tuple(LIMB_NAMES.index(n) for n in ("left_upper_arm", "right_upper_arm", "left_lower_arm",
                                            "right_lower_arm"))  # true_limbs labels (hands count as lower arms)


def _search_figures(det: lt.Detector, cap: lt.synthetic.SyntheticCapture, test: list[int],
                    masks: Callable[[list[int], torch.Tensor], torch.Tensor] | None) -> tuple[torch.Tensor, float]:
    """(L,) share of the test limb centres inside each frame's search boxes, and ms per frame to find the person."""
    order = [cap.joint_names.index(n) for n in JOINT_NAMES]
    centre = limb_poses(cap.joints[test][:, order].to(det.rig.dtype), det.limbs).centre  # (T, L, 3)
    inside = []
    for start in range(0, len(test), _BATCH):
        index = test[start : start + _BATCH]
        frames = cap.frames(index)
        silhouettes = None if masks is None else masks(index, frames)
        boxes, found = det.search_boxes(frames, silhouettes)  # (B, L, 2, 3), (B,)
        c = centre[start : start + _BATCH].to(boxes)
        inside.append(((c >= boxes[:, :, 0]) & (c <= boxes[:, :, 1])).all(-1) & found[:, None])
    if det.config.search == "world":
        return torch.cat(inside).double().mean(0), 0.0
    frames = cap.frames(test[:_BATCH])
    fg = det.background.foreground(frames, prior_fg=det.config.fg_prior) if masks is None else masks(test[:_BATCH],
                                                                                                       frames)
    need, voxel_m = det.config.views_needed(det.rig.num_views), det.config.person_voxel_m
    table = det.models.search.table(det.rig, voxel_m, need)  # as propose locates the person (built once there too)
    seconds = []
    for _ in range(5):
        start = time.perf_counter()
        det.models.search.locate(fg, det.rig, voxel_m, need, table=table)
        seconds.append(time.perf_counter() - start)
    return torch.cat(inside).double().mean(0), 1e3 * statistics.median(seconds) / len(frames)


def _figures(det: lt.Detector, cap: lt.synthetic.SyntheticCapture, test: list[int],
             masks: Callable[[list[int], torch.Tensor], torch.Tensor] | None) -> dict[str, float | str]:
    _, scores = evaluate_capture(det, cap, test, progress=False, masks=masks)
    inside, locate_ms = _search_figures(det, cap, test, masks)
    out: dict[str, float | str] = {"locate_ms_per_frame": round(locate_ms, 2)}
    out.update(_per_limb(scores, "", "top25", "best_mm"))
    for limb, share in zip(scores.limbs, inside.tolist(), strict=True):
        out[f"{_short(limb)}_in_region"] = round(share, 3)
    return out


def _short(limb: str) -> str:
    """The results' limb label: left_upper_arm -> L_upper_arm."""
    return limb.replace("left_", "L_").replace("right_", "R_")


def _per_limb(scores: LimbScores, prefix: str, recall: str, mm: str) -> dict[str, float]:
    """Each limb's recall and best-proposal median, strict and left/right-tolerant (``_lr``), as the entries
    ``{prefix}{limb}_{recall}``, ``{prefix}{limb}_{mm}`` and their ``_lr`` twins; with more than one proposal per
    limb also the median error of the nearest of them, ``{prefix}{limb}_nearest_mm`` (strict; no target)."""
    out = {}
    for limb, f in scores.as_dict().items():
        key = f"{prefix}{_short(limb)}"
        out[f"{key}_{recall}"] = round(f["recall"], 3)
        out[f"{key}_{recall}_lr"] = round(f["recall_tolerant"], 3)
        out[f"{key}_{mm}"] = round(f["best_error_mm"], 1)
        out[f"{key}_{mm}_lr"] = round(f["best_error_mm_tolerant"], 1)
        if scores.top_k > 1:
            out[f"{key}_nearest_mm"] = round(f["nearest_error_mm"], 1)
    return out


def _g_place(quick: bool, search: str, *, occlusion: bool = False, appearance: str = "views", sides: str = "facing",
             min_views: int | str | None = "auto", **rules: float | None) -> dict[str, float | str]:
    """G-place; ``rules``: ranking rules (``_RULES``) other than the defaults."""
    frames, train, test = (120, 50, list(range(60, 120, 4))) if quick else (211, 100, list(range(110, 211, 2)))
    cap = capture(seed=0, frames=frames)
    config = lt.DetectorConfig(search=search, occlusion=occlusion, appearance=appearance, sides=sides,
                               min_views=min_views, **rules)
    det = fitted_detector(cap, range(train), config, f"seed0-{frames}")
    out = _figures(det, cap, test, None)
    out["targets_met"] = _targets_met(out, det.limbs, median_mm=(100, 60))  # issue 14's
    return out


def _degraded(how: str, cap: lt.synthetic.SyntheticCapture, det: lt.Detector
              ) -> Callable[[list[int], torch.Tensor], torch.Tensor] | None:
    """The masks of a G-silhouette case: the detector's own silhouettes, degraded."""
    if how == "clean":
        return None

    def masks(index: list[int], frames: torch.Tensor) -> torch.Tensor:
        fg = det.background.foreground(frames, prior_fg=det.config.fg_prior)  # (B, V, H, W)
        if how == "arms_view0":
            arms = torch.isin(cap.true_limbs(index)[:, 0].long(), torch.tensor(_ARMS))  # (B, H, W)
            fg[:, 0] &= ~arms.to(fg.device)
        else:  # eroded30: holes, a random 30 % of the 16 x 16 pixel tiles of every view cleared
            b, v, h, w = fg.shape
            g = torch.Generator().manual_seed(index[0])
            tiles = torch.rand(b, v, -(-h // _TILE_PX), -(-w // _TILE_PX), generator=g) < 0.3
            holes = tiles.repeat_interleave(_TILE_PX, 2).repeat_interleave(_TILE_PX, 3)[..., :h, :w]
            fg &= ~holes.to(fg.device)
        return fg

    return masks


def _g_silhouette(how: str, quick: bool, min_views: int | str | None = "auto", silhouette_channel: bool = False
                  ) -> dict[str, float | str]:
    frames, train = (120, 100) if quick else (600, 500)
    cap = capture(seed=0, frames=frames)
    det = fitted_detector(cap, range(train), lt.DetectorConfig(silhouette_channel=silhouette_channel),
                          f"seed0-{frames}").with_config(min_views=min_views)
    return _figures(det, cap, list(range(train, frames)), _degraded(how, cap, det))


def _other_rig() -> lt.CameraRig:
    """G-rig's cameras: 6 (not 4) on a 4.2 m ring (not 4.6 m) at 1.6 m (not 2.3 m), the ring turned by 25 degrees."""
    rig = lt.synthetic.make_rig(6, (480, 640), radius_m=4.2, height_m=1.6)
    c, s = math.cos(math.radians(25)), math.sin(math.radians(25))
    turn = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=rig.dtype)
    return lt.CameraRig(rig.K, rig.dist, rig.R @ turn.T, rig.t, rig.image_size, rig.names)  # centres turned


def _g_rig(quick: bool) -> dict[str, float | str]:
    frames, train = (120, 100) if quick else (600, 500)
    det = fitted_detector(capture(seed=0, frames=frames), range(train), lt.DetectorConfig(), f"seed0-{frames}")
    other = lt.synthetic.make_capture(frames=frames, seed=0, rig=_other_rig())  # the same subject and walk
    moved = lt.runner.detector_for(det, other)  # with_rig + a silhouette model of the new cameras
    out = _figures(moved, other, list(range(train, frames)), None)
    out["targets_met"] = _targets_met(out, det.limbs, median_mm=(80, 50), strict_within=0.1)  # issue 15's
    return out


def _g_subjects(quick: bool, silhouette_channel: bool = False, crop_shift: float = 0.0, **rules: float | None
                ) -> dict[str, float | str]:
    """G-subjects; ``rules``: ranking rules (``_RULES``) other than the defaults; the other arguments are fitting
    settings."""
    frames, train = (120, 100) if quick else (600, 500)
    subjects = [capture(seed=s, frames=frames) for s in (0, 1, 2)]
    config = lt.DetectorConfig(silhouette_channel=silhouette_channel, crop_shift=crop_shift)
    det = fitted_detector(subjects, [range(train)] * 3, config, f"seeds0-2-{frames}")  # pooled
    test = capture(seed=3, frames=frames)  # another subject, the same cameras and room
    out = _figures(lt.runner.detector_for(det, test).with_config(**rules), test, list(range(train, frames)), None)
    out["targets_met"] = _targets_met(out, det.limbs, median_mm=(80, 50), strict_within=0.1)  # issue 15's
    return out


def _motion_test_frames(cap: lt.synthetic.SyntheticCapture) -> list[int]:
    """The frames whose whole person lies inside every view: the true silhouette touches no image border."""
    inside = []
    for start in range(0, len(cap), 50):
        m = cap.true_masks(range(start, min(start + 50, len(cap))))  # (B, V, H, W)
        border = m[..., 0, :].any(-1) | m[..., -1, :].any(-1) | m[..., :, 0].any(-1) | m[..., :, -1].any(-1)
        inside += (m.flatten(2).any(-1) & ~border).all(-1).tolist()
    return [i for i, ok in enumerate(inside) if ok]


def _g_motion(quick: bool, silhouette_channel: bool = False, peer: bool = True, crop_shift: float = 0.0,
              **rules: float | None) -> dict[str, float | str]:
    """G-motion, with the peer beside it (``peer``); ``rules``: ranking rules (``_RULES``) other than the defaults;
    ``silhouette_channel`` and ``crop_shift`` fitting settings."""
    if not _FIGURE8.exists():
        return {"skipped": f"development data not found at {_FIGURE8} (../shared/data beside the repository)"}
    frames, train = (120, 100) if quick else (600, 500)
    config = lt.DetectorConfig(silhouette_channel=silhouette_channel, crop_shift=crop_shift)
    det = fitted_detector(capture(seed=0, frames=frames), range(train), config, f"seed0-{frames}")
    walk = lt.synthetic.make_capture(frames=_FIGURE8_FRAMES, seed=0, motion=_FIGURE8, rig=det.rig)
    test = _motion_test_frames(walk)[: 12 if quick else None]
    out = _figures(lt.runner.detector_for(det, walk).with_config(**rules), walk, test, None)
    out["frames"] = len(test)
    out["targets_met"] = _targets_met(out, det.limbs, median_mm=(80, 50), strict_within=0.1)  # issue 15's
    if not peer:
        return out
    why_not = peer_mediapipe.available()
    if why_not is not None:
        out["peer"] = f"skipped: {why_not}"
        return out
    pixels, visibility, ms = peer_mediapipe.mediapipe_keypoints(walk.frames(test))
    peer = peer_mediapipe.peer_scores(walk.rig, pixels, visibility, walk.joints[test].double(), det.limbs)
    out["peer_ms_per_frame"] = round(ms, 1)
    out.update(_per_limb(peer, "peer_", "within100", "mm"))
    peer_mm = peer.as_dict()
    below = sum(out[f"{_short(n)}_best_mm"] < peer_mm[n]["best_error_mm"] for n in det.limbs)
    out["below_peer"] = f"{below}/{len(det.limbs)}"  # limbs whose strict best median is below the peer's
    return out


def _targets_met(out: dict[str, float | str], limbs: tuple[str, ...], median_mm: tuple[float, float],
                 strict_within: float | None = None) -> str:
    """How many of the issues' per-limb targets ``out`` meets: tolerant top-25 >= 75 % each arm, >= 90 % head and
    calves; tolerant best median <= ``median_mm`` (arms, the others); with ``strict_within``, strict top-25 within
    that share of tolerant."""
    met = 0
    for k in map(_short, limbs):
        arm = "arm" in k
        met += (out[f"{k}_top25_lr"] >= (0.75 if arm else 0.9)) + (out[f"{k}_best_mm_lr"] <= median_mm[0 if arm else 1])
        if strict_within is not None:
            met += out[f"{k}_top25"] >= out[f"{k}_top25_lr"] - strict_within
    return f"{met}/{(2 if strict_within is None else 3) * len(limbs)}"


def cases(quick: bool) -> list[Metric]:
    """G-place, G-silhouette (arms removed from view 0; 30 % erosion) and the clean default protocol."""
    defaults = lt.DetectorConfig()
    params = {"views": 4, "size": [480, 640], "seed": 0, "search": "person", "appearance": "views", "sides": "facing",
              "min_views": "auto", **{rule: getattr(defaults, rule) for rule in _RULES}}
    place = {"train": "0-99", "test": "110-210 every 2nd"}
    out = [Metric(_GROUP, "g_place", lambda: _g_place(quick, "person"), {**params, **place}),
           Metric(_GROUP, "g_place_composite", lambda: _g_place(quick, "person", appearance="composite"),
                  {**params, **place, "appearance": "composite (the paper's)"}),
           Metric(_GROUP, "g_place_occlusion", lambda: _g_place(quick, "person", occlusion=True),
                  {**params, **place, "occlusion": True}),
           Metric(_GROUP, "g_place_sides_any", lambda: _g_place(quick, "person", sides="any"),
                  {**params, **place, "sides": "any"}),
           Metric(_GROUP, "g_place_world", lambda: _g_place(quick, "world", appearance="composite", sides="any",
                                                             min_views=None, **dict.fromkeys(_RULES)),
                  {**params, **place, "search": "world (the paper's boxes)", "appearance": "composite",
                   "sides": "any", "min_views": "all", **dict.fromkeys(_RULES)})]
    out.append(Metric(_GROUP, "g_rig", lambda: _g_rig(quick),
                      {**params, "train": "0-499 on the 4 cameras", "test": "500-599 on 6 other cameras (4.2 m ring, "
                       "1.6 m high, turned 25 deg)"}))
    subjects = {"train": "subjects 0, 1, 2, frames 0-499 each, pooled", "test": "subject 3, 500-599"}
    out.append(Metric(_GROUP, "g_subjects", lambda: _g_subjects(quick), {**params, **subjects}))
    out.append(Metric(_GROUP, "g_subjects_together", lambda: _g_subjects(quick, apart_m=None),
                      {**params, **subjects, "apart_m": None}))
    out.append(Metric(_GROUP, "g_subjects_bent", lambda: _g_subjects(quick, elbow_deg=None),
                      {**params, **subjects, "elbow_deg": None}))
    out.append(Metric(_GROUP, "g_subjects_centres", lambda: _g_subjects(quick, silhouette_cost=None),
                      {**params, **subjects, "silhouette_cost": None}))
    out.append(Metric(_GROUP, "g_subjects_unjoined", lambda: _g_subjects(quick, joint_sigma_m=None),
                      {**params, **subjects, "joint_sigma_m": None}))
    out.append(Metric(_GROUP, "g_subjects_silhouette_channel", lambda: _g_subjects(quick, silhouette_channel=True),
                      {**params, **subjects, "silhouette_channel": True}))
    out.append(Metric(_GROUP, "g_subjects_crop_shift", lambda: _g_subjects(quick, crop_shift=_CROP_SHIFT),
                      {**params, **subjects, "crop_shift": _CROP_SHIFT, "shifted_parts": "lower_arm"}))
    motion = {"train": "0-499 (circle walk)", "test": "walk_figure8.bvh, frames with the whole person in every view"}
    out.append(Metric(_GROUP, "g_motion", lambda: _g_motion(quick),
                      {**params, **motion, "peer": "MediaPipe Pose 0.10.14 (complexity 1, video mode) per view + DLT "
                       "over views with visibility >= 0.5"}))
    out.append(Metric(_GROUP, "g_motion_together", lambda: _g_motion(quick, peer=False, apart_m=None),
                      {**params, **motion, "apart_m": None}))
    out.append(Metric(_GROUP, "g_motion_bent", lambda: _g_motion(quick, peer=False, elbow_deg=None),
                      {**params, **motion, "elbow_deg": None}))
    out.append(Metric(_GROUP, "g_motion_centres", lambda: _g_motion(quick, peer=False, silhouette_cost=None),
                      {**params, **motion, "silhouette_cost": None}))
    out.append(Metric(_GROUP, "g_motion_unjoined", lambda: _g_motion(quick, peer=False, joint_sigma_m=None),
                      {**params, **motion, "joint_sigma_m": None}))
    out.append(Metric(_GROUP, "g_motion_silhouette_channel", lambda: _g_motion(quick, silhouette_channel=True,
                                                                                peer=False),
                      {**params, **motion, "silhouette_channel": True}))
    out.append(Metric(_GROUP, "g_motion_crop_shift", lambda: _g_motion(quick, peer=False, crop_shift=_CROP_SHIFT),
                      {**params, **motion, "crop_shift": _CROP_SHIFT, "shifted_parts": "lower_arm"}))
    for min_views in ("auto", None):  # the defaults (3 of the 4 views), then the paper's rule (every view)
        for how in ("clean", "arms_view0", "eroded30"):
            name = f"g_silhouette_{how}" + ("" if min_views == "auto" else "_every_view")
            out.append(Metric(_GROUP, name, lambda h=how, k=min_views: _g_silhouette(h, quick, k),
                              {**params, "train": "0-499", "test": "500-599", "masks": how,
                               "min_views": min_views or "all"}))
    for how in ("clean", "arms_view0", "eroded30"):  # what ragged silhouettes cost crops that hold them
        out.append(Metric(_GROUP, f"g_silhouette_{how}_silhouette_channel",
                          lambda h=how: _g_silhouette(h, quick, silhouette_channel=True),
                          {**params, "train": "0-499", "test": "500-599", "masks": how, "silhouette_channel": True}))
    return out
