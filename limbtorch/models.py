"""The fitted-model types: ``DetectorConfig`` (every setting of fitting and detection) and ``LimbModels`` (the
fitted per-limb state). ``training`` makes them, ``io.model`` stores them, ``Detector`` runs them."""

from __future__ import annotations

import json
import math
import operator
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
from torch import Tensor

from limbtorch._check import check_positive, check_shape
from limbtorch.body import LIMB_NAMES, PAPER_LIMB_NAMES, limb
from limbtorch.eigen import EigenBank, EigenModel, RatioBank
from limbtorch.person import PersonSearch
from limbtorch.pose import PoseBank, PoseTable

__all__ = ["APPEARANCES", "RUN_TIME_FIELDS", "SEARCHES", "SIDES", "DetectorConfig", "LimbModels"]

SEARCHES = ("person", "world")  # DetectorConfig.search: person-relative regions, or the paper's world boxes
APPEARANCES = ("views", "composite")  # DetectorConfig.appearance: per-view models summed, or the paper's composite
SIDES = ("facing", "any")  # DetectorConfig.sides: left limbs on the person's left (by the head's facing), or anywhere


def _part(limb_name: str) -> str:
    """A limb's part: its name without ``left_`` / ``right_`` ("left_calf" -> "calf")."""
    return limb_name.removeprefix("left_").removeprefix("right_")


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
        silhouette_channel: each view's crop also holds the crop of that view's silhouette (``crops.extract_crops``):
            the person's shape around the limb, which no clothing, skin or lighting changes. Fitting then needs
            silhouettes of the training frames (a background model or ``masks=``), and scoring those of the scored
            frames. Off by default: on the built-in capture (``benchmarks`` ``generalisation`` group) it lets models
            fitted on three subjects find the limbs of a fourth (G-subjects 21 of 21 targets, 17 without), but the
            scores then trust the silhouettes, and ragged ones (G-silhouette: holes, or a view's arms missing) cost
            the arms 7-38 points of top-25 recall where crops of the image alone lose none.
        appearance: how a candidate's crops are scored. "views" (default): one eigen model pair per limb over
            single-view crops pooled from every training camera, the views' log ratios summed (a model tied to no
            camera index, so a limb seen from another side than in training still scores); "composite": the
            paper's multi-view composite, the V crops concatenated in camera order and scored as one vector.
        explained_variance: share of variance the eigen models keep (the paper's 80 %).
        train_turns_deg: in-plane turns, degrees, of the training crops of the limbs of ``turned_parts``: their
            single-view models (``appearance="views"``) also learn each training crop with its sampling lattice
            turned by each of these angles (``crops.crop_views(angle_deg=)``), so that a limb swinging further
            than it did in training still looks like itself. The composite models and the pose tables learn the
            unturned crops only. () = off (model files of format 5 and older have none). On the
            ``generalisation`` benchmarks, +-10 degrees on the lower arms and calves: G-motion's strict best
            medians 101 -> 78 mm (left lower arm), 48 -> 28 and 35 -> 24 mm (calves), for +1 to +7 mm on the
            default protocol and +8 to +17 mm on G-subjects' calves and left lower arm; +-20 degrees cost the
            default protocol up to 28 mm (subject 1's left calf); with the upper arms turned too, G-motion's right
            upper arm went 105 -> 132-139 mm.
        turned_parts: the parts (limb names without ``left_`` / ``right_``) whose single-view models learn the
            turned crops.
        crop_shift: the crops of the limbs of ``shifted_parts`` are taken this share of the limb's length from its
            centre along its axis, toward the distal joint (negative: toward the proximal one), in training and in
            the search; each proposal's position is its crop point moved back along its pose axis by that share of
            the limb's median training length (``crop_offsets``), so it is still the limb's centre. 0 (default):
            crops at the centre (the paper). On the ``generalisation`` benchmarks, 0.25 on the lower arms
            (``g_motion_crop_shift``, ``g_subjects_crop_shift``): G-motion's strict best medians 72 / 40 -> 54 / 32
            mm (lower arms), 45 -> 42 (right upper arm), 34 -> 39 (left upper arm); G-subjects' arms 74 / 78 / 27 /
            50 -> 71 / 74 / 24 / 49 mm. Not the default: run as the default through the whole ``accuracy`` and
            ``generalisation`` groups every target still holds, but the lower arms (left / right) mostly lose
            elsewhere: G-rig 14 / 22 -> 18 / 37 mm, the default protocol 16 / 22 -> 13 / 25 (subject 0) and 15 / 23
            -> 16 / 31 (subject 1), G-place 12 / 19 -> 15 / 18. ``Detector.score_limbs`` then needs the hypotheses'
            axes.
        shifted_parts: the parts whose crops ``crop_shift`` moves.
        search: where each limb is searched for. "person" (default): in a region relative to the person, who is
            located in every frame from the silhouettes alone (``limbtorch.person``; the region learned relative
            to the person located the same way in training), so limbs are found wherever the person stands;
            "world": in the paper's fixed boxes, the span of the training centres (the test frames must repeat
            the training places).
        person_voxel_m: voxel side of the coarse visual hull that locates the person, metres.
        box_margin_m: growth of each limb's box or region (the span of its training centres or offsets) on every
            side.
        n_rays: rays per limb and frame for the carving search.
        step_m: step along each ray (the paper's 5 cm).
        max_candidates: silhouette-consistent candidates scored per limb and frame (a random subset when the
            search finds more; fixed so that scoring has a fixed cost).
        min_views: a candidate must be on the silhouette of at least this many views (None: all V, the paper);
            with fewer, a view whose silhouette misses a limb does not veto it, and each candidate is scored on the
            views whose image it falls in (the exact marginal of the eigen models over those views): a view whose
            silhouette misses it still shows it. "auto" (default): V - 1 with 4 or more cameras, every view with
            fewer (``views_needed``); on the built-in capture, with view 0's arms removed from its silhouettes, the
            arms' top-25 recall stays 100 % with 3 of 4 (49-61 % with every view required).
        occlusion: score each candidate without the views in which it is hidden behind the person's own body (the
            visual hull at half ``person_voxel_m`` on the line of sight: ``carving.hidden_views``), by the exact
            marginal of the eigen models over the views left (the paper's suggested self-occlusion reasoning). Off
            by default: on the built-in capture it costs accuracy (``benchmarks`` ``generalisation`` group).
        sides: "facing" (default): a left limb's candidates that lie more than 5 cm on the person's right are not
            proposed (and the mirror for right limbs), the person's left taken from the head's best proposal (its
            pose's left axis, from the nearest training crops of every view, summed over the views) through the
            head's centre, where the views agree well enough: the arms at a mean resultant length of 0.5, the legs
            at 0.9 (a calf swings up to 0.3 m ahead of its hip, where a facing 20 degrees off moves it across, and
            the head turns into a curve); a limb left with no candidate keeps them all. "any": no such rule (the
            paper). Only with "head" among the limbs.
        apart_m: a left limb and its right twin (the calves, the upper arms, the lower arms) are not proposed in one
            place: the twins' proposals are re-scored by a joint model of the pair in which the two lie at least
            this far apart, metres (``scoring.apart_twins``: each proposal's log ratio less what its twin loses by
            making room for it), and sorted again (after ``support_m``'s rule; the refinement takes the first
            ``refine_top`` in that order). None: off (the paper). On the built-in capture's figure-eight
            walk (``benchmarks`` ``generalisation`` group, G-motion) both calves' best proposals sat on one leg in
            50 of 110 frames; with the rule the right calf's strict best median is 26 mm instead of 176 mm, the left
            calf's 59 mm instead of 43 mm (README; measured when the refinement took the best log ratios).
        elbow_deg: an upper arm's best proposal is not its elbow: the upper arm's proposals whose centre lies nearer
            its lower arm's best proposal than an elbow bent this far from straight allows (centres a/2 and b/2
            from the elbow, a and b the limbs' training lengths: 0.19 m at 90 degrees on the built-in subject) drop
            below its best proposal that does not (``scoring.clear_of``, after ``apart_m``'s rule; the upper-arm
            model also fires on the elbow, the lower arm's is surer there). None: off (the paper). Picked on the
            G-motion split of the ``generalisation`` benchmark (90 degrees, against a walk's elbow bend); a motion
            that bends the elbows further (folded arms) wants a larger angle or None.
        silhouette_cost: a proposal's whole limb lies on the silhouettes, not only its centre (which the search
            placed there): once the pose is known, each view takes this many log-ratio units times the share of the
            limb's segment (its centre -+ half its training length along the pose axis, 8 points end to end) that
            falls off that view's silhouette (``scoring.off_silhouette``; scores never rise), before the joint rule.
            A view whose image does not hold the proposal's centre does not count. None: off (the paper). Picked on
            the ``generalisation`` benchmark's replayed proposals among 10 - 80 per view (20: G-subjects' upper arms'
            tolerant best medians 103 / 92 -> 74 / 69 mm with the joint rule, in one run at 0e3272e; G-silhouette's
            tiles-cleared case pays most, its right lower arm 29 -> 36 mm).
        joint_sigma_m: limbs that meet at a joint (upper and lower arm at the elbow; thigh and calf, torso and head
            where the config has them) get their best proposals together: the two proposals, one of each limb's
            ``top_k``, that maximise the sum of their log ratios less d^2 / (2 sigma^2), d the distance between
            the joint as the two place it (each proposal's centre and pose axis, half its limb's training length
            along it; ``body.joint_pairs``, ``scoring.joint_first``), go first; the proposals above them drop to
            just below (scores never rise). After the pose lookup and the rules above; ``apart_m``'s rule then runs
            again, so that a twin's best does not land on its twin's (it can reorder what this rule put first).
            None: off (the paper).
            Picked on the ``generalisation`` benchmark among 0.02 - 0.2 m (0.03: G-motion's upper arms 53 / 74
            -> 39 / 49 mm strict best median, G-subjects' 158 / 200 -> 104 / 109 mm, on their proposals).
        support_m: each limb's best proposal is the best of its best-supported place, not a lone spike: a proposal's
            support is the tempered likelihood mass of the proposals within this distance of it (metres;
            ``scoring.support_first``), the best-supported one names the place, and proposals elsewhere scoring at or
            above that place's best drop to just below it (scores never rise); then ``apart_m``'s rule. The same
            candidates are kept (with ``refine_top=0`` the same proposals); the refinement takes the first
            ``refine_top`` in this order. None: off (the paper). Model files saved before it existed load with the
            default, 0.1. Its effect on the ``generalisation`` group: README.
        support_temperature: T of the support, log-ratio units: ``T log sum exp(log ratio / T)`` over a place's
            proposals (the larger, the more its weaker proposals count; T -> 0 is the plain best score).
        off_axis: with the person-relative search, a limb's candidates nearer the person's vertical axis (through the
            located centre) than its centre came in training, less 2 cm (``PersonSearch.inner``; the arms 0.16-0.21 m
            on the built-in capture, the head and calves 0), are not proposed; a limb left with no candidate keeps
            them all. An arm's best proposal otherwise often sits on the torso on new motion: G-motion's left upper
            arm's tolerant best median 128 -> 45 mm, G-subjects' right lower arm 162 -> 77 mm (README). False: off
            (the paper); models fitted before limbtorch learned it (format 4 and older) have no clearance.
        top_k: proposals kept per limb and frame (the paper's 25).
        refine_top: score a 3x3x3 grid of offsets (step/3 apart) around each of the first this many proposals (by
            the ``support_m`` and ``apart_m`` rules' ranking, else by log ratio) and keep the best of each (the
            paper's suggested refinement below the step size; 0 = off).
        background_per_frame: non-limb crops per training frame and limb for the background eigen model.
        background_clearance_m: a background point lies this far outside the limb's surface, at least.
        background_components: Gaussians per pixel of the silhouette model.
        background_fit_frames: background frames (evenly spread) the silhouette model is fitted on by EM.
        fg_prior: prior probability of foreground for the silhouettes (0.5: P(fg) >= P(bg), the paper's rule).
        frames_per_batch: frames processed together (memory: their images, and frames x limbs x
            max_candidates crops).
        chunk_points: points per crop-sampling call on the CPU (``crops.crop_vectors``; the crops, and so the
            models and proposals, do not depend on it).
        seed: seed of the generator used by ``fit`` and, by default, by ``propose``.
    """

    limbs: tuple[str, ...] = PAPER_LIMB_NAMES
    crop_size_px: tuple[int, int] = (8, 8)
    crop_scale: float = 1.2
    grey: bool = True
    silhouette_channel: bool = False
    appearance: str = "views"
    explained_variance: float = 0.8
    train_turns_deg: tuple[float, ...] = (-10.0, 10.0)
    turned_parts: tuple[str, ...] = ("lower_arm", "calf")
    crop_shift: float = 0.0
    shifted_parts: tuple[str, ...] = ("lower_arm",)
    search: str = "person"
    person_voxel_m: float = 0.1
    box_margin_m: float = 0.15
    n_rays: int = 5000
    step_m: float = 0.05
    max_candidates: int = 2048
    min_views: int | str | None = "auto"
    occlusion: bool = False
    sides: str = "facing"
    apart_m: float | None = 0.1
    elbow_deg: float | None = 90.0
    silhouette_cost: float | None = 20.0
    joint_sigma_m: float | None = 0.03
    support_m: float | None = 0.1
    support_temperature: float = 20.0
    off_axis: bool = True
    top_k: int = 25
    refine_top: int = 5
    background_per_frame: int = 12
    background_clearance_m: float = 0.05
    background_components: int = 3
    background_fit_frames: int = 30
    fg_prior: float = 0.5
    frames_per_batch: int = 4
    chunk_points: int = 1024
    seed: int = 0

    @property
    def turned_limbs(self) -> tuple[str, ...]:
        """The limbs, in ``limbs`` order, whose single-view models learn the turned training crops
        (``turned_parts``)."""
        return tuple(n for n in self.limbs if _part(n) in self.turned_parts)

    @property
    def crop_offsets(self) -> tuple[float, ...]:
        """Per limb, in ``limbs`` order, where its crops are taken: this share of its length from its centre along
        its axis (``crop_shift`` for the limbs of ``shifted_parts``, else 0)."""
        return tuple(self.crop_shift if _part(n) in self.shifted_parts else 0.0 for n in self.limbs)

    @property
    def image_channels(self) -> int:
        """Channels of the image in each crop: 1 (grey) or 3 (RGB); the silhouette channel comes after them."""
        return 1 if self.grey else 3

    def views_needed(self, num_views: int) -> int | None:
        """``min_views`` for a rig of ``num_views`` cameras: "auto" is V - 1 when V >= 4, else None; None means
        every view (the paper)."""
        if self.min_views == "auto":
            return num_views - 1 if num_views >= 4 else None
        return self.min_views  # type: ignore[return-value]

    def __post_init__(self) -> None:
        if isinstance(self.limbs, str):
            raise TypeError(f"limbs: expected a sequence of limb names, got the string {self.limbs!r}")
        object.__setattr__(self, "limbs", tuple(self.limbs))
        counts = ("n_rays", "max_candidates", "top_k", "refine_top", "background_per_frame", "background_components",
                  "background_fit_frames", "frames_per_batch", "chunk_points", "seed")
        for name in counts:
            object.__setattr__(self, name, _as_int(getattr(self, name), name))
        for name in ("crop_scale", "explained_variance", "person_voxel_m", "box_margin_m", "step_m",
                     "background_clearance_m", "fg_prior"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name}: expected a finite number, got {value!r}")
        for name in ("apart_m", "support_m", "joint_sigma_m"):
            if getattr(self, name) is not None:
                check_positive(getattr(self, name), name, "a positive finite distance in metres or None")
        elbow = self.elbow_deg
        if elbow is not None and (isinstance(elbow, bool) or not isinstance(elbow, (int, float))
                                  or not 0 < elbow < 180):
            raise ValueError(f"elbow_deg: expected an angle in (0, 180) degrees or None, got {elbow!r}")
        if self.silhouette_cost is not None:
            check_positive(self.silhouette_cost, "silhouette_cost", "a positive finite cost per view (log-ratio units) "
                           "or None")
        check_positive(self.support_temperature, "support_temperature", "a positive finite number (log-ratio units)")
        for name, what in (("train_turns_deg", "angles in degrees"), ("turned_parts", "part names"),
                           ("shifted_parts", "part names")):
            value = getattr(self, name)
            if isinstance(value, (str, bytes)) or not hasattr(value, "__iter__"):
                raise TypeError(f"{name}: expected a sequence of {what}, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        try:
            angles = tuple(float(a) for a in self.train_turns_deg if not isinstance(a, (bool, str, bytes)))
        except (TypeError, ValueError):
            angles = ()
        if len(angles) != len(self.train_turns_deg) or not all(math.isfinite(a) and a % 360 for a in angles):
            raise ValueError(f"train_turns_deg: expected finite angles in degrees, none a whole turn (0, 360, ...), "
                             f"got {self.train_turns_deg!r}")
        if len(set(angles)) != len(angles):
            raise ValueError(f"train_turns_deg: expected distinct angles, got {self.train_turns_deg!r}")
        object.__setattr__(self, "train_turns_deg", angles)
        parts = {_part(n) for n in LIMB_NAMES}
        for name in ("turned_parts", "shifted_parts"):
            if not all(isinstance(p, str) and p in parts for p in getattr(self, name)):
                raise ValueError(f"{name}: expected parts among {sorted(parts)}, got {getattr(self, name)!r}")
        shift = self.crop_shift
        if isinstance(shift, bool) or not isinstance(shift, (int, float)) or not -0.5 < shift < 0.5:
            raise ValueError(f"crop_shift: expected a share of the limb's length in (-0.5, 0.5), got {shift!r}")
        object.__setattr__(self, "crop_shift", float(shift))
        if self.min_views is not None and self.min_views != "auto":
            if isinstance(self.min_views, str):
                raise ValueError(f"min_views: expected an int, 'auto' or None, got {self.min_views!r}")
            object.__setattr__(self, "min_views", _as_int(self.min_views, "min_views"))
            if self.min_views < 1:
                raise ValueError(f"min_views: expected at least 1 view (or None: all), got {self.min_views}")
        if self.appearance not in APPEARANCES:
            raise ValueError(f"appearance: expected one of {APPEARANCES}, got {self.appearance!r}")
        if self.search not in SEARCHES:
            raise ValueError(f"search: expected one of {SEARCHES}, got {self.search!r}")
        if self.sides not in SIDES:
            raise ValueError(f"sides: expected one of {SIDES}, got {self.sides!r}")
        for name in ("grey", "silhouette_channel", "occlusion", "off_axis"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name}: expected a bool, got {type(getattr(self, name)).__name__}")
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
        positive = {"crop_scale": self.crop_scale, "step_m": self.step_m, "person_voxel_m": self.person_voxel_m,
                    "n_rays": self.n_rays,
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

    boxes: (L, 2, 3) where each limb's centre can be, metres (the paper's world-fixed search, ``search="world"``).
    extents: (L, 2) crop (height_m, width_m).
    appearance: L eigen models of limb crops; background: L eigen models of non-limb crops.
    poses: L pose tables.
    search: the person-relative search regions (``search="person"``); None when fitted for the world boxes only.
    view_appearance, view_background: L eigen models each of single-view crops (D / V), pooled over the training
        cameras (``appearance="views"``); None in models fitted before they existed.
    length: (L,) each limb's median training length (proximal to distal joint), metres; None in models fitted
        before it was kept.
    view_poses: L pose tables of single-view crops (every training camera's crop of every training frame): the
        view models' coefficients and the limb's rotation relative to that camera's line of sight
        (``pose.ray_frames``), for the pose from any view; None in models fitted before they existed.
    ratio: (derived) both eigen models of every limb stacked for one-matmul scoring (view_ratio: the single-view
        pair; view_bank: the single-view limb models stacked, the pose lookup's coefficients in views mode).
    bank: (derived) the appearance models stacked (the pose lookup's coefficients of all limbs at once).
    pose_bank: (derived) the pose tables stacked.
    """

    boxes: Tensor
    extents: Tensor
    appearance: tuple[EigenModel, ...]
    background: tuple[EigenModel, ...]
    poses: tuple[PoseTable, ...]
    search: PersonSearch | None = None
    view_appearance: tuple[EigenModel, ...] | None = None
    view_background: tuple[EigenModel, ...] | None = None
    length: Tensor | None = None
    view_poses: tuple[PoseTable, ...] | None = None
    ratio: RatioBank = field(init=False, repr=False)
    view_ratio: RatioBank | None = field(init=False, repr=False)
    view_bank: EigenBank | None = field(init=False, repr=False)
    bank: EigenBank = field(init=False, repr=False)
    pose_bank: PoseBank = field(init=False, repr=False)
    view_pose_bank: PoseBank | None = field(init=False, repr=False)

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
        if self.search is not None:
            if not isinstance(self.search, PersonSearch):
                raise TypeError(f"search: expected a PersonSearch or None, got {type(self.search).__name__}")
            check_shape(self.search.regions, f"{n_limbs} 2 3", "search.regions")
        if self.length is not None:
            check_shape(self.length, f"{n_limbs}", "length")
            if not bool(((self.length > 0) & (self.length < math.inf)).all()):
                raise ValueError("length: expected positive finite limb lengths")
        if (self.view_appearance is None) != (self.view_background is None):
            raise ValueError("view_appearance, view_background: expected both or neither")
        view_ratio, view_bank = None, None
        if self.view_appearance is not None:
            if not (len(self.view_appearance) == len(self.view_background) == n_limbs):  # type: ignore[arg-type]
                raise ValueError(f"view_appearance, view_background: expected {n_limbs} models each")
            view_bank = EigenBank.stack(self.view_appearance)
            view_ratio = RatioBank.pair(view_bank, EigenBank.stack(self.view_background))  # type: ignore[arg-type]
            if self.appearance[0].mean.shape[0] % view_ratio.weights.shape[1]:
                raise ValueError(f"view_appearance: expected models of D / V entries, D = "
                                 f"{self.appearance[0].mean.shape[0]}, got {view_ratio.weights.shape[1]}")
        object.__setattr__(self, "view_ratio", view_ratio)
        object.__setattr__(self, "view_bank", view_bank)
        bank = EigenBank.stack(self.appearance)
        object.__setattr__(self, "ratio", RatioBank.pair(bank, EigenBank.stack(self.background)))
        object.__setattr__(self, "bank", bank)
        object.__setattr__(self, "pose_bank", PoseBank.stack(self.poses))
        if self.view_poses is not None and (self.view_appearance is None or len(self.view_poses) != n_limbs):
            raise ValueError(f"view_poses: expected {n_limbs} tables, with single-view models")
        object.__setattr__(self, "view_pose_bank", None if self.view_poses is None else
                           PoseBank.stack(self.view_poses))

    def training_views(self) -> int | None:
        """V of the training rig: the composite's D over the single-view models' (None without single-view
        models)."""
        if self.view_ratio is None:
            return None
        return self.appearance[0].mean.shape[0] // self.view_ratio.weights.shape[1]

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> LimbModels:
        """A copy on ``device`` / in ``dtype``."""
        return LimbModels(self.boxes.to(device=device, dtype=dtype), self.extents.to(device=device, dtype=dtype),
                          tuple(m.to(device, dtype) for m in self.appearance),
                          tuple(m.to(device, dtype) for m in self.background),
                          tuple(p.to(device, dtype) for p in self.poses),
                          None if self.search is None else self.search.to(device, dtype),
                          *(None if m is None else tuple(e.to(device, dtype) for e in m)
                            for m in (self.view_appearance, self.view_background)),
                          None if self.length is None else self.length.to(device=device, dtype=dtype),
                          None if self.view_poses is None else tuple(p.to(device, dtype) for p in self.view_poses))


def _as_int(value: Any, name: str) -> int:
    """An integer argument as int (numpy integers too); TypeError for bools, floats and the rest."""
    if not isinstance(value, bool):
        try:
            return operator.index(value)
        except TypeError:
            pass
    raise TypeError(f"{name}: expected an int, got {type(value).__name__} {value!r}")


# DetectorConfig fields that with_config may change
RUN_TIME_FIELDS = ("appearance", "search", "sides", "apart_m", "elbow_deg", "silhouette_cost", "joint_sigma_m",
                   "support_m", "support_temperature", "off_axis", "n_rays", "step_m", "max_candidates", "min_views",
                   "occlusion", "top_k", "refine_top", "fg_prior", "frames_per_batch", "chunk_points", "seed")
