"""Carving: ray-box intersection, the batched ray sampler, the hull sampler, the dense visual hull."""

from __future__ import annotations

import functools
import math

import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from limbtorch.cameras import CameraRig, look_at
from limbtorch.carving import (
    Candidates,
    Hull,
    hidden_views,
    pick_compact,
    pick_valid,
    ray_box_intersect,
    ray_table,
    sample_candidates,
    table_bytes,
    visual_hull,
    voxel_table,
)
from limbtorch.viz import reproject_hull
from tests import reference
from tests.conftest import assert_close


# ---------------------------------------------------------------------- factories (also used by benchmarks)
def make_rig(views: int = 4, size: tuple[int, int] = (60, 80), *, radius_m: float = 3.0, focal: float | None = None,
             k1: float = -0.1, sizes: list[tuple[int, int]] | None = None, dtype: torch.dtype = torch.float64,
             device: torch.device | str = "cpu") -> CameraRig:
    """V cameras on a ring of ``radius_m`` at 1.6 m height, looking at (0, 0, 1); z up, mild barrel distortion.

    Cached (building a rig checks its distortion for folding, which takes a while).
    """
    return _make_rig(views, tuple(size), radius_m, focal, k1, None if sizes is None else tuple(map(tuple, sizes)),
                     dtype, str(device))


@functools.lru_cache(maxsize=32)
def _make_rig(views: int, size: tuple[int, int], radius_m: float, focal: float | None, k1: float,
              sizes: tuple | None, dtype: torch.dtype, device: str) -> CameraRig:
    h, w = size
    ang = torch.arange(views, dtype=torch.float64) * 2 * math.pi / views + 0.3
    eye = torch.stack([radius_m * ang.cos(), radius_m * ang.sin(), torch.full_like(ang, 1.6)], -1)
    target = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(views, 3)
    R, t = look_at(eye, target, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    f = focal if focal is not None else 0.9 * w
    K = torch.tensor([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1]], dtype=torch.float64).expand(views, 3, 3)
    dist = torch.tensor([k1, 0.01, 1e-3, -1e-3, 0.0], dtype=torch.float64).expand(views, 5)
    image_size = torch.tensor(sizes if sizes is not None else [size] * views)
    return CameraRig(K.clone(), dist.clone(), R, t, image_size).to(device=device, dtype=dtype)


def sphere_masks(rig: CameraRig, centres: torch.Tensor, radii: torch.Tensor) -> torch.Tensor:
    """(B, V, H, W) silhouettes of one sphere per frame (centres (B, 3), radii (B,)), by ray casting."""
    table = ray_table(rig)
    d = table.directions  # (V, H, W, 3)
    o = rig.centers[:, None, None, :]  # (V, 1, 1, 3)
    rel = centres[:, None, None, None, :].to(d) - o  # (B, V, 1, 1, 3)
    along = (rel * d).sum(-1)  # (B, V, H, W)
    miss2 = (rel * rel).sum(-1) - along.square()
    return table.valid & (along > 0) & (miss2 <= radii[:, None, None, None].to(d).square())


def make_scene(frames: int = 2, views: int = 4, size: tuple[int, int] = (60, 80), seed: int = 0,
               dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu"
               ) -> tuple[torch.Tensor, CameraRig, torch.Tensor]:
    """Masks (B, V, H, W) of random spheres near (0, 0, 1), the rig, and two boxes around them (L=2)."""
    masks = _scene_masks(frames, views, tuple(size), seed)
    boxes = torch.tensor([[[-0.5, -0.5, 0.5], [0.5, 0.5, 1.5]], [[-0.2, -0.4, 0.9], [0.3, 0.1, 1.4]]])
    return (masks.clone().to(device), make_rig(views, size, dtype=dtype, device=str(device)),
            boxes.to(device=device, dtype=dtype))


@functools.lru_cache(maxsize=16)
def _scene_masks(frames: int, views: int, size: tuple[int, int], seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centres = torch.tensor([0.0, 0.0, 1.0]) + 0.2 * (torch.rand(frames, 3, generator=g) - 0.5)
    radii = 0.25 + 0.15 * torch.rand(frames, generator=g)
    return sphere_masks(make_rig(views, size), centres.double(), radii.double())


# ---------------------------------------------------------------------- ray-box intersection
def test_ray_box_worked_example() -> None:
    # Unit box, ray along +x from x=-1 at (y, z) = (0.5, 0.5): enters at t=1, leaves at t=2 (by hand).
    o = torch.tensor([[-1.0, 0.5, 0.5], [0.5, 0.5, 0.5], [-1.0, 2.0, 0.5], [2.0, 0.5, 0.5]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 2.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    box = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    t_near, t_far, hit = ray_box_intersect(o, d, box)
    assert hit.tolist() == [True, True, False, False]  # parallel outside the y slab; box behind the origin
    assert_close(t_near, torch.tensor([1.0, 0.0, 0.0, 0.0]))  # inside: t_near = 0; no hit: zeros
    assert_close(t_far, torch.tensor([2.0, 0.25, 0.0, 0.0]))  # dir length 2: z = 1 at t = 0.25


def test_ray_box_zero_direction_on_the_boundary_is_not_nan() -> None:
    # Origin exactly on the y = 0 face with a zero y component: 0 * inf would be NaN in a naive slab test.
    t_near, t_far, hit = ray_box_intersect(torch.tensor([-1.0, 0.0, 0.5]), torch.tensor([1.0, 0.0, 0.0]),
                                           torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]))
    assert bool(hit) and torch.isfinite(t_near) and torch.isfinite(t_far)
    assert_close(torch.stack([t_near, t_far]), torch.tensor([1.0, 2.0]))


def test_ray_box_broadcasts_and_matches_face_reference(dtype: torch.dtype, device: torch.device) -> None:
    g = torch.Generator().manual_seed(1)
    o = (torch.rand(200, 3, generator=g) * 4 - 2).double()
    d = torch.nn.functional.normalize(torch.randn(200, 3, generator=g).double(), dim=-1)
    d[::7, 0] = 0  # zero components
    lo = torch.rand(5, 1, 3, generator=g).double() - 0.5
    boxes = torch.stack([lo, lo + 0.2 + torch.rand(5, 1, 3, generator=g).double()], -2)  # (5, 1, 2, 3)
    t_near, t_far, hit = ray_box_intersect(o.to(device, dtype), d.to(device, dtype), boxes.to(device, dtype))
    assert hit.shape == (5, 200)
    for i in range(5):
        for n in range(200):
            rn, rf, rh = reference.ray_box_faces(o[n].tolist(), d[n].tolist(), boxes[i, 0].tolist())
            assert bool(hit[i, n]) == rh
            if rh:
                tol = 1e-9 if dtype == torch.float64 else 1e-5
                assert abs(float(t_near[i, n]) - rn) < tol and abs(float(t_far[i, n]) - rf) < tol


def test_ray_box_shared_origin_broadcasts_like_expanded() -> None:
    g = torch.Generator().manual_seed(4)
    o = torch.tensor([-1.0, 0.5, 0.4], dtype=torch.float64)
    d = torch.nn.functional.normalize(torch.randn(50, 3, generator=g, dtype=torch.float64), dim=-1)
    box = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    for got, want in zip(ray_box_intersect(o, d, box), ray_box_intersect(o.expand(50, 3), d, box), strict=True):
        assert torch.equal(got, want)


def test_ray_box_gradients_are_finite_with_zero_direction_components() -> None:
    o = torch.tensor([[0.5, 0.5, -1.0]], dtype=torch.float64, requires_grad=True)
    d = torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64)
    box = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    t_near, t_far, hit = ray_box_intersect(o, d, box)
    (t_near + t_far).sum().backward()
    assert hit.all() and torch.equal(o.grad, torch.tensor([[0.0, 0.0, -4.0]], dtype=torch.float64))
    d = d.clone().requires_grad_(True)  # found in review: the zero components' gradients were NaN
    t_near, t_far, _ = ray_box_intersect(o.detach(), d, box)
    (t_near + t_far).sum().backward()
    assert torch.equal(d.grad, torch.tensor([[0.0, 0.0, -12.0]], dtype=torch.float64))


def test_ray_box_with_infinite_bounds_is_a_half_space() -> None:
    # Found in review: the substitution meant for zero directions cut t_far of boxes that never end to t_near.
    box = torch.tensor([[-math.inf, -math.inf, 0.0], [math.inf, math.inf, math.inf]], dtype=torch.float64)
    t_near, t_far, hit = ray_box_intersect(torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64),
                                           torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), box)
    assert bool(hit) and float(t_near) == 1.0 and float(t_far) == math.inf
    t_near, t_far, hit = ray_box_intersect(torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64),
                                           torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), box)
    assert not bool(hit)  # parallel to the half-space, outside it


coord = st.floats(-3, 3, allow_nan=False, width=64)


@example(o=(1.0, 0.0, 0.0), d=(-2.2e-311, 0.0, 0.0), lo=(0.0, 0.0, 0.0), ext=(0.0, 0.0, 0.0),
         zero=(False, False, False))  # a subnormal component: its reciprocal overflows (found by hypothesis)
@settings(max_examples=300, deadline=None)
@given(o=st.tuples(coord, coord, coord), d=st.tuples(coord, coord, coord),
       lo=st.tuples(coord, coord, coord), ext=st.tuples(*[st.floats(0, 2, width=64)] * 3),
       zero=st.tuples(st.booleans(), st.booleans(), st.booleans()))
def test_ray_box_fuzz(o, d, lo, ext, zero) -> None:
    d = [0.0 if z else c for c, z in zip(d, zero, strict=True)]
    box = torch.tensor([lo, [a + e for a, e in zip(lo, ext, strict=True)]], dtype=torch.float64)
    t_near, t_far, hit = ray_box_intersect(torch.tensor(o, dtype=torch.float64), torch.tensor(d, dtype=torch.float64),
                                           box)
    assert torch.isfinite(t_near) and torch.isfinite(t_far) and t_near >= 0
    if not any(d):  # a zero ray is its origin: hit iff inside
        assert bool(hit) == all(box[0, a] <= o[a] <= box[1, a] for a in range(3))
        return
    if hit:  # the points at both ends and the middle lie in the box (up to rounding)
        scale = 1e-9 * (1 + max(abs(c) for c in o) + float(t_far) * max(abs(c) for c in d))
        for t in (t_near, t_far, 0.5 * (t_near + t_far)):
            p = torch.tensor(o, dtype=torch.float64) + t * torch.tensor(d, dtype=torch.float64)
            assert ((p >= box[0] - scale) & (p <= box[1] + scale)).all()
    rn, rf, rh = reference.ray_box_faces(list(o), d, box.tolist())
    mid = [o[a] + 0.5 * (rn + rf) * d[a] for a in range(3)]
    robust = rh and rf - rn > 1e-6 and all(box[0, a] + 1e-6 < mid[a] < box[1, a] - 1e-6 for a in range(3))
    if robust:  # a hit through the interior (not grazing a face or an edge) must be found
        tol = 1e-6 * max(1.0, abs(rf))  # relative for huge t (a near-zero direction component)
        assert bool(hit) and abs(float(t_near) - rn) < tol and abs(float(t_far) - rf) < tol


def test_ray_box_nan_direction_never_hits_inside_the_sampler() -> None:
    # The sampler's rays of invalid table pixels may be NaN: not hit. Callers get a ValueError.
    from limbtorch.carving.box import _ray_box

    box = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)
    origin, nan = torch.full((3,), 0.5, dtype=torch.float64), torch.tensor([math.nan, 1.0, 0.0], dtype=torch.float64)
    t_near, t_far, hit = _ray_box(origin, nan, box)
    assert not bool(hit) and float(t_near) == 0 and float(t_far) == 0
    with pytest.raises(ValueError, match="dirs"):
        ray_box_intersect(origin, nan, box)


def test_ray_box_errors() -> None:
    with pytest.raises(ValueError, match="boxes"):
        ray_box_intersect(torch.zeros(3), torch.ones(3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="origins"):
        ray_box_intersect(torch.zeros(2), torch.ones(3), torch.zeros(2, 3))
    with pytest.raises(TypeError, match="dirs"):
        ray_box_intersect(torch.zeros(3), torch.ones(3, dtype=torch.int64), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="dirs"):  # found in review: an infinite direction hit at t = 0
        ray_box_intersect(torch.full((3,), 2.0), torch.tensor([math.inf, 0.0, 0.0]), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="origins"):
        ray_box_intersect(torch.tensor([math.inf, 0.0, 0.0]), torch.ones(3), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="boxes"):
        ray_box_intersect(torch.zeros(3), torch.ones(3), torch.tensor([[0.0, 0.0, math.nan], [1.0, 1.0, 1.0]]))


# ---------------------------------------------------------------------- ray sampler
def test_sample_candidates_matches_loop_reference(dtype: torch.dtype, device: torch.device) -> None:
    masks, rig, boxes = make_scene(frames=2, views=3, size=(30, 40), dtype=dtype, device=device)
    n_rays, step, n_steps = 6, 0.1, 11
    gen = torch.Generator(device=device).manual_seed(5)
    cand = sample_candidates(masks, rig, boxes, n_rays, step, gen, max_steps=n_steps)
    gen = torch.Generator(device=device).manual_seed(5)
    points, valid = reference.carve_rays_loop(masks.cpu(), make_rig(3, (30, 40), dtype=dtype), boxes.cpu(), n_rays,
                                             step, gen, n_steps)
    assert cand.points.shape == (2, 2, n_rays * n_steps, 3) and cand.valid.shape == (2, 2, n_rays * n_steps)
    assert cand.valid.sum() > 20  # the scene gives candidates
    mismatch = (cand.valid.cpu() != valid).sum()
    assert mismatch <= (0 if dtype == torch.float64 else 2)  # float32: a point may sit on a pixel border
    both = cand.valid.cpu() & valid
    assert_close(cand.points.cpu()[both], points[both], atol=1e-9 if dtype == torch.float64 else 1e-4, rtol=0)


def test_per_frame_boxes_match_the_loop_reference_and_shared_boxes() -> None:
    masks, rig, boxes = make_scene(frames=3, views=3, size=(30, 40))
    shift = torch.tensor([[0.0, 0.0, 0.0], [0.15, -0.1, 0.05], [-0.2, 0.1, -0.1]], dtype=boxes.dtype)
    per_frame = boxes[None] + shift[:, None, None]  # (B, L, 2, 3): each frame its own boxes
    n_rays, step, n_steps = 6, 0.1, 11
    cand = sample_candidates(masks, rig, per_frame, n_rays, step, torch.Generator().manual_seed(5), max_steps=n_steps)
    points, valid = reference.carve_rays_loop(masks, rig, per_frame, n_rays, step, torch.Generator().manual_seed(5),
                                             n_steps)
    assert cand.valid.sum() > 20 and torch.equal(cand.valid, valid)
    assert_close(cand.points[valid], points[valid], atol=1e-9, rtol=0)
    inside = ((cand.points >= per_frame[:, :, None, 0]) & (cand.points <= per_frame[:, :, None, 1])).all(-1)
    assert inside[cand.valid].all()
    # The same boxes in every frame, given per frame, give what the shared (L, 2, 3) boxes give.
    for sampler in ("rays", "hull"):
        shared = sample_candidates(masks, rig, boxes, n_rays, step, 7, sampler=sampler, max_candidates=50)
        expanded = sample_candidates(masks, rig, boxes.expand(3, -1, -1, -1), n_rays, step, 7, sampler=sampler,
                                     max_candidates=50)
        assert torch.equal(shared.valid, expanded.valid) and torch.equal(shared.points, expanded.points)
    hull = sample_candidates(masks, rig, per_frame, n_rays, step, 7, sampler="hull", max_candidates=50)
    inside = ((hull.points >= per_frame[:, :, None, 0]) & (hull.points <= per_frame[:, :, None, 1])).all(-1)
    assert hull.valid.sum() > 20 and inside[hull.valid].all()
    with pytest.raises(ValueError, match="boxes"):
        sample_candidates(masks, rig, per_frame[:2], n_rays, step, 7)  # 2 frames of boxes for 3 frames of masks
    with pytest.raises(ValueError, match="inverted"):
        sample_candidates(masks, rig, per_frame.flip(2), n_rays, step, 7)


def test_chunking_and_the_compact_search_give_the_same_candidates(monkeypatch: pytest.MonkeyPatch) -> None:
    # Rays are walked in chunks sorted by segment length; neither the chunk size nor the order changes the
    # candidates, and the detector's compact search holds exactly the padded layout's valid points.
    import limbtorch.carving._walk as ray_walk

    masks, rig, boxes = make_scene(frames=2)
    a = sample_candidates(masks, rig, boxes, 60, 0.05, torch.Generator().manual_seed(1))
    monkeypatch.setattr(ray_walk, "_CHUNK_RAY_POINTS", 37)
    b = sample_candidates(masks, rig, boxes, 60, 0.05, torch.Generator().manual_seed(1))
    assert torch.equal(a.valid, b.valid) and torch.equal(a.points, b.points) and a.valid.any()
    everything = a.valid.shape[-1]  # a subset as large as the padded layout keeps every valid point
    c = sample_candidates(masks, rig, boxes, 60, 0.05, torch.Generator().manual_seed(1), max_candidates=everything)
    assert torch.equal(c.valid.sum(-1), a.valid.sum(-1))  # per frame and limb
    assert torch.equal(c.valid, torch.arange(everything) < c.valid.sum(-1, keepdim=True))  # valid ones first
    for g in range(c.valid[..., 0].numel()):  # the same points (unique rows come sorted)
        got = c.points.flatten(0, 1)[g][c.valid.flatten(0, 1)[g]]
        want = a.points.flatten(0, 1)[g][a.valid.flatten(0, 1)[g]]
        assert torch.equal(torch.unique(got, dim=0), torch.unique(want, dim=0))


def test_a_step_budget_walks_a_prefix_of_each_limbs_rays() -> None:
    # With a budget each frame's limb walks its rays in the order drawn until they reach it: its candidates are
    # the unbudgeted search's candidates of a prefix of its rays, and fewer of them.
    from limbtorch.carving._common import _Draws
    from limbtorch.carving.rays import _ray_search

    masks, rig, boxes = make_scene(frames=2)
    boxes = boxes.expand(2, -1, -1, -1)
    n_rays, n_steps = 200, 31

    def search(budget: int | None) -> tuple[torch.Tensor, torch.Tensor]:
        draws = _Draws(torch.Generator().manual_seed(3), 2)
        index, points = _ray_search(masks, rig, boxes, n_rays, 0.05, n_steps, draws, ray_table(rig),
                                    step_budget=budget)
        order = index.argsort()
        return index[order], points[order]

    full, full_points = search(None)
    part, part_points = search(40)
    assert 0 < part.numel() < full.numel()
    kept = torch.isin(full, part)
    assert torch.equal(full[kept], part) and torch.equal(full_points[kept], part_points)  # the same steps
    group, ray = full // (n_rays * n_steps), full // n_steps % n_rays
    for g in group.unique():  # per frame and limb: the rays walked come before the rays left out
        walked, left = ray[(group == g) & kept], ray[(group == g) & ~kept]
        assert walked.numel() and (left.numel() == 0 or walked.max() < left.min())
    # the detector's budget (10 steps per candidate kept) still fills max_candidates here
    cand = sample_candidates(masks, rig, boxes, n_rays, 0.05, torch.Generator().manual_seed(3), rays=ray_table(rig),
                             max_candidates=20)
    assert cand.valid.all()


def test_sample_candidates_table_equals_direct_rays() -> None:
    masks, rig, boxes = make_scene(frames=2)
    a = sample_candidates(masks, rig, boxes, 50, 0.05, torch.Generator().manual_seed(0))
    b = sample_candidates(masks, rig, boxes, 50, 0.05, torch.Generator().manual_seed(0), rays=ray_table(rig))
    assert torch.equal(a.valid, b.valid)
    assert_close(a.points, b.points, atol=1e-9, rtol=0)


@pytest.mark.parametrize("min_views", [None, 3, 2])
@pytest.mark.parametrize("k1", [-0.2, -0.35])
def test_clipping_rays_to_the_silhouette_boxes_changes_nothing(monkeypatch: pytest.MonkeyPatch, k1: float,
                                                              min_views: int | None) -> None:
    # With a ray table, each ray's steps are first clipped to the part of its segment that projects into every
    # other view's silhouette box (in undistorted coordinates, widened by a pixel margin); the exact tests then
    # give the same candidates as without the clipping, for mild and strong barrel distortion (both fold), an
    # empty view and several frames.
    import limbtorch.carving._cull as cull
    import limbtorch.carving.rays as rays

    rig = make_rig(4, (60, 80), k1=k1)
    assert rig.valid_radius.isfinite().all()
    g = torch.Generator().manual_seed(4)
    centres = torch.tensor([0.0, 0.0, 1.0]) + 0.3 * (torch.rand(3, 3, generator=g) - 0.5)
    masks = sphere_masks(rig, centres.double(), torch.tensor([0.15, 0.25, 0.2], dtype=torch.float64))
    masks[2, 1] = False
    boxes = torch.tensor([[[-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]], [[-0.3, -0.3, 0.6], [0.3, 0.3, 1.4]]],
                         dtype=torch.float64)
    table = ray_table(rig)
    _, _, _, fg, counts = rays._draw_pixels(masks, torch.zeros(3, 1, 1, dtype=torch.float64),
                                               torch.zeros(3, 1, 1, dtype=torch.float64))
    assert cull._silhouette_boxes(masks, rig, table, fg, counts) is not None  # the clipping is on here
    clipped = sample_candidates(masks, rig, boxes, 300, 0.02, torch.Generator().manual_seed(0), rays=table,
                                min_views=min_views)
    monkeypatch.setattr(cull, "_CULL_AREA", 0.0)  # no box qualifies: no clipping
    assert cull._silhouette_boxes(masks, rig, table, fg, counts) is None
    plain = sample_candidates(masks, rig, boxes, 300, 0.02, torch.Generator().manual_seed(0), rays=table,
                              min_views=min_views)
    assert torch.equal(clipped.valid, plain.valid) and torch.equal(clipped.points, plain.points)
    assert clipped.valid[:2].any() and (min_views is not None or not clipped.valid[2].any())


def _clipped_and_plain(monkeypatch: pytest.MonkeyPatch, masks: torch.Tensor, rig: CameraRig, box: torch.Tensor,
                       n_rays: int, step: float) -> tuple[Candidates, Candidates]:
    import limbtorch.carving._cull as cull

    table = ray_table(rig)
    clipped = sample_candidates(masks, rig, box, n_rays, step, torch.Generator().manual_seed(0), rays=table)
    monkeypatch.setattr(cull, "_CULL_AREA", 0.0)
    plain = sample_candidates(masks, rig, box, n_rays, step, torch.Generator().manual_seed(0), rays=table)
    return clipped, plain


def test_clipping_near_a_distortion_fold_keeps_every_candidate(monkeypatch: pytest.MonkeyPatch) -> None:
    # Found in review: strong barrel distortion folding just inside the image corners; points on one foreground
    # pixel of view 0 near the fold lie farther from its centre's ray than a margin taken at the pixel's radius.
    rig = make_rig(4, (60, 80), k1=-0.45)
    masks = torch.zeros(1, 4, 60, 80, dtype=torch.bool)
    masks[0, 0, 19, 79] = True
    masks[0, 1, 15, 3] = True
    masks[0, 2:] = True
    d = ray_table(rig).directions[1, 15, 3]
    a, b = rig.centers[1] + 1.30 * d, rig.centers[1] + 1.45 * d
    box = torch.stack([torch.minimum(a, b) - 0.005, torch.maximum(a, b) + 0.005])[None]
    clipped, plain = _clipped_and_plain(monkeypatch, masks, rig, box, 64, 0.001)
    _, ref = reference.carve_rays_loop(masks, rig, box, 64, 0.001, torch.Generator().manual_seed(0),
                                       plain.valid.shape[-1] // 64)
    assert torch.equal(plain.valid, ref) and ref.sum() > 100
    assert torch.equal(clipped.valid, plain.valid)


def test_clipping_with_a_lens_that_is_not_one_to_one_keeps_every_candidate(monkeypatch: pytest.MonkeyPatch) -> None:
    # Found in review: strong tangential terms send points at undistorted radius ~2 back into the image (the
    # radial model never folds, so they are valid), far from the silhouette's rays.
    v = 4
    ang = torch.arange(v, dtype=torch.float64) * 2 * math.pi / v + 0.3
    eye = torch.stack([3 * ang.cos(), 3 * ang.sin(), torch.full_like(ang, 1.6)], -1)
    eye[0] = torch.tensor([0.2, 0.1, 1.3], dtype=torch.float64)  # camera 0 close to the subject
    R, t = look_at(eye, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(v, 3),
                   torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    K = torch.tensor([[72.0, 0, 39.5], [0, 72.0, 29.5], [0, 0, 1]], dtype=torch.float64).expand(v, 3, 3).clone()
    dist = torch.tensor([-0.2, 0.02, 0.02, -0.03, 0.0], dtype=torch.float64).expand(v, 5).clone()
    rig = CameraRig(K, dist, R, t, torch.tensor([[60, 80]] * v))
    masks = sphere_masks(rig, torch.tensor([[0.15, 0.05, 1.25]], dtype=torch.float64),
                         torch.tensor([0.12], dtype=torch.float64))
    p = torch.tensor([0.1037, 0.1402, 1.2892], dtype=torch.float64)
    clipped, plain = _clipped_and_plain(monkeypatch, masks, rig, torch.stack([p - 0.03, p + 0.03])[None], 400, 0.005)
    assert plain.valid.sum() > 10
    assert torch.equal(clipped.valid, plain.valid)


def test_no_clipping_by_a_lens_valid_at_every_radius() -> None:
    # Found in review: a lens that does not fold by r = 20 (valid radius inf) can still bring points from farther
    # out back into the image (here k3 = -1e-9 folds at r ~ 23), so such views get no silhouette box.
    from limbtorch.lens import pixel_margin, ring_bounds

    rig = make_rig(2, (60, 80), k1=0.0)
    odd = CameraRig(rig.K, torch.tensor([[0.0, 0.0, 0.0, 0.0, -1e-9], [-0.2, 0.0, 0.0, 0.0, 0.0]],
                                        dtype=torch.float64), rig.R, rig.t, rig.image_size)
    assert not odd.valid_radius[0].isfinite() and odd.valid_radius[1].isfinite()
    rings = ring_bounds(odd.dist, odd.valid_radius, odd.distortion_bounds[1])
    margin = pixel_margin(odd.K, rings, torch.full((1, 2), 0.2, dtype=torch.float64))
    assert margin[0, 0] == math.inf and margin[0, 1] < 0.1


def test_box_interval_holds_every_point_inside_the_boxes() -> None:
    # Brute force: points on a fine grid of t that lie in front of and inside every other view's box lie in
    # [lo, hi].
    import limbtorch.carving._cull as cull

    rig = make_rig(3, (60, 80))
    g = torch.Generator().manual_seed(7)
    own = torch.randint(0, 3, (1, 400), generator=g)
    dirs = torch.nn.functional.normalize(torch.tensor([0.0, 0.0, 1.0]) - rig.centers[own[0]].float()
                                         + 0.6 * torch.randn(400, 3, generator=g), dim=-1).double()[None]
    lo_xy = -0.3 + 0.3 * torch.rand(1, 3, 2, generator=g, dtype=torch.float64)
    boxes_2d = torch.stack([lo_xy[..., 0], lo_xy[..., 0] + 0.2, lo_xy[..., 1], lo_xy[..., 1] + 0.2], -1)
    boxes_2d[0, 2] = math.nan  # left out
    lo, hi = cull._box_interval(rig, own, dirs, boxes_2d)
    t = torch.linspace(0, 8, 4001, dtype=torch.float64)
    pts = rig.centers[own[0]][:, None] + t[:, None] * dirs[0][:, None]  # (R, T, 3)
    cam = torch.einsum("vab,rtb->vrta", rig.R, pts) + rig.t[:, None, None]  # (V, R, T, 3)
    xy = cam[..., :2] / cam[..., 2:]
    box = boxes_2d[0][:, None, None]  # (V, 1, 1, 4)
    inside = ((cam[..., 2] > 0) & (xy[..., 0] >= box[..., 0]) & (xy[..., 0] <= box[..., 1])
              & (xy[..., 1] >= box[..., 2]) & (xy[..., 1] <= box[..., 3]))
    inside[2] = True
    inside |= torch.arange(3)[:, None, None] == own[0][None, :, None]  # the own view is not a condition
    ok = inside.all(0)  # (R, T)
    assert ok.any() and (~ok).any()
    assert ((t >= lo[0][:, None]) & (t <= hi[0][:, None]) | ~ok).all()
    assert (lo[0] > hi[0]).any() or (hi[0] - lo[0] < 8).any()  # it does clip


def test_box_interval_side_through_the_source_centre_parallel_to_the_ray() -> None:
    # Camera 1 at the origin, camera 0 at (0, 0, 1) in front of it; view 1's box has x_lo = 0, the line through
    # camera 0's centre (alpha = 0). Rays with x = +-0 run along that side (beta = +-0): every point of them lies
    # on the side, inside the box, so nothing may be cut.
    import limbtorch.carving._cull as cull

    K = torch.tensor([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3)
    R = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    t = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 0.0]], dtype=torch.float64)  # camera 0's centre (0, 0, 1)
    rig = CameraRig(K, torch.zeros(2, 5, dtype=torch.float64), R, t, torch.tensor([[60, 80]] * 2))
    dirs = torch.tensor([[[0.0, 0.1, 1.0], [-0.0, 0.1, 1.0], [0.0, -0.0, 1.0], [-0.0, 0.0, 1.0]]],
                        dtype=torch.float64)
    boxes_2d = torch.tensor([[[math.nan] * 4, [0.0, 0.5, -0.5, 0.5]]], dtype=torch.float64)
    lo, hi = cull._box_interval(rig, torch.zeros(1, 4, dtype=torch.long), dirs, boxes_2d)
    assert (lo <= 0).all() and (hi == math.inf).all(), (lo, hi)
    lo, hi = cull._box_interval(rig, torch.zeros(1, 1, dtype=torch.long), dirs[:, :1] * math.nan, boxes_2d)
    assert lo.item() == -math.inf and hi.item() == math.inf  # a NaN direction bounds nothing, no NaN out


def test_order_statistic_equals_sort() -> None:
    # The k-of-V interval's network against torch.sort: every k, both ends, ties and infinities, 1 to 16 views.
    import limbtorch.carving._cull as cull

    g = torch.Generator().manual_seed(11)
    for views in (1, 2, 3, 4, 7, 16):
        values = torch.randint(-3, 4, (2, views, 500), generator=g).to(torch.float64)  # many ties
        values[values == 3] = math.inf
        values[values == -3] = -math.inf
        for k in range(views):
            assert torch.equal(cull._order_statistic(values, k), values.sort(1).values[:, k])
            assert torch.equal(cull._order_statistic(values, k, largest=True),
                               values.sort(1, descending=True).values[:, k])
        with pytest.raises(ValueError, match="k"):
            cull._order_statistic(values, views, largest=True)


def test_segment_minima_loop_and_scatter_agree() -> None:
    import limbtorch.carving._cull as cull

    g = torch.Generator().manual_seed(3)
    counts = torch.tensor([5, 0, 1, 12, 0, 7])
    values = torch.randn(4, int(counts.sum()), generator=g, dtype=torch.float64)
    values[2, 9] = math.nan  # in the fourth segment
    want = torch.stack([part.amin(1) if part.shape[1] else torch.full((4,), math.inf, dtype=torch.float64)
                        for part in values.split(counts.tolist(), 1)])
    for scatter in (False, True):
        torch.testing.assert_close(cull._segment_minima(values, counts, scatter=scatter), want, equal_nan=True,
                                   atol=0, rtol=0)


def test_true_indices_equal_nonzero() -> None:
    from limbtorch.carving.rays import _true_indices

    g = torch.Generator().manual_seed(5)
    for n, p in ((0, 0.5), (5, 0.5), (64, 0.0), (1000, 0.02), (1003, 0.5), (4096, 1.0)):
        mask = torch.rand(n + 3, generator=g) < p
        for view in (mask[:n], mask[3:]):  # storage offsets 0 and 3
            assert torch.equal(_true_indices(view), view.nonzero()[:, 0])


def test_groups_cover_every_ray_with_steps_once_longest_first() -> None:
    import limbtorch.carving._walk as walk

    g = torch.Generator().manual_seed(8)
    count = torch.cat([torch.randint(0, 60, (3000,), generator=g), torch.zeros(500, dtype=torch.long)])
    group = torch.randint(0, 6, (3500,), generator=g)  # 2 frames x 3 views
    seen = []
    for frame, view, chunks in walk._groups(count, group, 3):
        for rays, width, ragged in chunks:
            assert (group[rays] == frame * 3 + view).all() and int(count[rays].max()) == width
            assert (count[rays] * 2 >= width).all() or rays.numel() * width <= walk._CHUNK_RAY_POINTS // 4 + width
            assert ragged == bool((count[rays] != width).any())
            assert (count[rays].diff() <= 0).all()
            seen.append(rays)
    seen = torch.cat(seen)
    assert torch.equal(seen.sort().values, (count > 0).nonzero()[:, 0])


@pytest.mark.parametrize(("views", "table", "budget"), [(4, True, None), (4, True, 60), (3, False, None),
                                                      (5, False, 80), (2, True, None)])
def test_batched_walk_takes_the_grouped_walks_steps(device: torch.device, dtype: torch.dtype, views: int,
                                                     table: bool, budget: int | None) -> None:
    # The batched walk of the every-view test (all frames and cameras at once, each step tested in all V views but
    # its own) keeps exactly the steps of the walk by (frame, camera) groups, bit for bit (the k-of-V test walks
    # batched only: test_k_of_v_ray_sampler_matches_loop_reference).
    from limbtorch.carving._common import _Draws
    from limbtorch.carving.rays import _ray_search

    masks, rig, boxes = make_scene(frames=3, views=views, size=(30, 40), dtype=dtype, device=device)
    masks[1, views - 1, :, :20] = False  # one view sees half the person
    boxes = boxes.expand(3, -1, -1, -1)
    found = []
    for batched in (False, True):
        draws = _Draws(torch.Generator(device=device).manual_seed(4), 3)
        index, points = _ray_search(masks, rig, boxes, 40, 0.05, 31, draws, ray_table(rig) if table else None,
                                    step_budget=budget, batched=batched)
        order = index.argsort()
        found.append((index[order], points[order]))
    (index, points), (batch_index, batch_points) = found
    assert index.numel() > 100 and torch.equal(batch_index, index) and torch.equal(batch_points, points)


@pytest.mark.parametrize(("views", "min_views", "batched"), [(4, None, False), (4, None, True), (4, 3, None),
                                                             (5, 2, None), (2, None, False)])
def test_float32_step_tests_keep_a_float64_walks_steps_and_points(monkeypatch: pytest.MonkeyPatch, device: torch.device,
                                                                  views: int, min_views: int | None,
                                                                  batched: bool | None) -> None:
    # A float64 rig's steps are tested in float32 (_walk._test_dtype) and their points made in float64: the same
    # steps and bit for bit the same points as a walk tested in float64 (they could differ only for a point within
    # float32 rounding of a pixel's edge; none of these scenes has one).
    import limbtorch.carving._walk as walk
    from limbtorch.carving._common import _Draws
    from limbtorch.carving.rays import _ray_search

    masks, rig, boxes = make_scene(frames=3, views=views, size=(30, 40), dtype=torch.float64, device=device)
    masks[1, views - 1, :, :20] = False
    boxes = boxes.expand(3, -1, -1, -1)
    found = []
    for test_dtype, tested_in in ((lambda d: d, torch.float64), (walk._test_dtype, torch.float32)):
        monkeypatch.setattr(walk, "_test_dtype", test_dtype)
        for table in (None, ray_table(rig)):
            assert (walk._walk_constants(rig) if table is None else table.walk).centres.dtype == tested_in
            draws = _Draws(torch.Generator(device=device).manual_seed(4), 3)
            index, points = _ray_search(masks, rig, boxes, 40, 0.05, 31, draws, table, min_views, batched=batched)
            order = index.argsort()
            found.append((index[order], points[order]))
    assert found[0][0].numel() > 100 and found[0][1].dtype == torch.float64
    for index, points in found[1:]:
        assert torch.equal(index, found[0][0]) and torch.equal(points, found[0][1])


def test_ray_table_normalized_coordinates() -> None:
    rig = make_rig(2, (60, 80))
    table = ray_table(rig)
    pix = torch.tensor([[0.0, 0.0], [40.0, 30.0], [79.0, 59.0]], dtype=torch.float64)
    for v in range(2):
        want = rig.undistort(torch.full((3,), v), pix)
        assert_close(table.normalized[v, pix[:, 1].long(), pix[:, 0].long()], want, atol=1e-9, rtol=0)


def test_candidates_are_silhouette_consistent_and_inside_boxes() -> None:
    masks, rig, boxes = make_scene(frames=3)
    cand = sample_candidates(masks, rig, boxes, 200, 0.05, torch.Generator().manual_seed(2))
    assert isinstance(cand, Candidates)
    assert cand.valid.any(-1).all()  # every frame and limb finds some
    pts = cand.points[cand.valid.all(0).any(0)[None].expand_as(cand.valid) & cand.valid]
    assert pts.numel() > 0
    for b in range(3):
        for lb in range(2):
            p = cand.points[b, lb][cand.valid[b, lb]]
            assert ((p >= boxes[lb, 0] - 1e-9) & (p <= boxes[lb, 1] + 1e-9)).all()
            for v in range(rig.num_views):
                assert all(reference.pixel_lookup(rig, masks[b, v], v, q) for q in p[:10])
    assert (cand.points[~cand.valid] == 0).all()


def test_steps_go_from_the_midpoint_outwards() -> None:
    # A box larger than the sphere, all masks full: every in-segment step is valid; step 0 is the midpoint.
    rig = make_rig(2, (30, 40))
    masks = torch.ones(1, 2, 30, 40, dtype=torch.bool)
    box = torch.tensor([[[-0.6, -0.6, 0.4], [0.6, 0.6, 1.6]]], dtype=torch.float64)
    cand = sample_candidates(masks, rig, box, 20, 0.02, torch.Generator().manual_seed(0), max_steps=5)
    pts, valid = cand.points.reshape(20, 5, 3), cand.valid.reshape(20, 5)
    ok = valid.all(1)  # rays whose segment holds all five steps
    assert ok.any()
    gaps = (pts[ok, 1:] - pts[ok, :1]).norm(dim=-1)  # distances of steps 1..4 from the midpoint
    assert_close(gaps, torch.tensor([0.02, 0.02, 0.04, 0.04], dtype=torch.float64).expand_as(gaps), atol=1e-12,
                 rtol=0)
    assert ((pts[ok, 1] - pts[ok, 0]) * (pts[ok, 2] - pts[ok, 0])).sum(-1).lt(0).all()  # +1 and -1 opposite


def test_empty_silhouette_box_missed_and_box_behind_give_nothing() -> None:
    masks, rig, boxes = make_scene(frames=2)
    masks[1] = False  # frame 1: empty silhouettes
    far_box = torch.tensor([[[20.0, 20.0, 20.0], [21.0, 21.0, 21.0]]], dtype=torch.float64)  # no ray crosses it
    behind = rig.centers[0] + 2.0 * (rig.centers[0] - torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    behind_box = torch.stack([behind - 0.3, behind + 0.3])[None]  # behind camera 0
    all_boxes = torch.cat([boxes, far_box, behind_box])
    cand = sample_candidates(masks, rig, all_boxes, 100, 0.05, torch.Generator().manual_seed(0))
    assert torch.isfinite(cand.points).all()
    assert not cand.valid[1].any()
    assert cand.valid[0, :2].any() and not cand.valid[0, 2:].any()


def test_one_empty_view_empties_the_frame() -> None:
    masks, rig, boxes = make_scene(frames=1)
    masks[0, 2] = False  # a point must be foreground in every view
    cand = sample_candidates(masks, rig, boxes, 100, 0.05, torch.Generator().manual_seed(0))
    assert not cand.valid.any()


def test_cameras_of_different_sizes_ignore_the_padding() -> None:
    sizes = [(60, 80), (50, 70), (60, 80)]
    rig = make_rig(3, (60, 80), sizes=sizes)
    masks = sphere_masks(rig, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), torch.tensor([0.3]))
    garbage = masks.clone()
    garbage[0, 1, 50:, :] = True  # padding of camera 1 (its image is 50 x 70)
    garbage[0, 1, :, 70:] = True
    a = sample_candidates(masks, rig, torch.tensor([[[-0.5, -0.5, 0.5], [0.5, 0.5, 1.5]]], dtype=torch.float64),
                          100, 0.05, torch.Generator().manual_seed(3))
    b = sample_candidates(garbage, rig, torch.tensor([[[-0.5, -0.5, 0.5], [0.5, 0.5, 1.5]]], dtype=torch.float64),
                          100, 0.05, torch.Generator().manual_seed(3))
    assert torch.equal(a.valid, b.valid) and a.valid.any()


def test_same_generator_same_candidates_and_int_seed() -> None:
    masks, rig, boxes = make_scene()
    a = sample_candidates(masks, rig, boxes, 30, 0.05, torch.Generator().manual_seed(9))
    b = sample_candidates(masks, rig, boxes, 30, 0.05, 9)
    assert torch.equal(a.valid, b.valid) and torch.equal(a.points, b.points)


def test_hull_sampler() -> None:
    masks, rig, boxes = make_scene(frames=2)
    cand = sample_candidates(masks, rig, boxes, 10, 0.05, torch.Generator().manual_seed(0), sampler="hull",
                             max_steps=4)
    assert cand.points.shape == (2, 2, 40, 3)
    assert cand.valid.all()  # plenty of hull voxels in both boxes
    hull = visual_hull(masks, rig, torch.tensor([[-0.5, -0.5, 0.5], [0.5, 0.5, 1.5]], dtype=torch.float64), 0.05)
    centres = hull.centres().reshape(-1, 3)
    for b in range(2):
        occ = centres[hull.occupied[b].flatten()]
        d = torch.cdist(cand.points[b].reshape(-1, 3), occ).amin(1)
        assert d.max() < 1e-6  # every candidate is an occupied voxel centre (cdist rounds at ~1e-8)
        assert len({tuple(p.tolist()) for p in cand.points[b, 0]}) == 40  # without replacement
    few = sample_candidates(masks, rig, boxes, 4000, 0.05, torch.Generator().manual_seed(0), sampler="hull",
                            max_steps=1)
    assert few.points.shape == (2, 2, 4000, 3) and not few.valid.all() and few.valid.any()


def test_sample_candidates_errors() -> None:
    masks, rig, boxes = make_scene(frames=1)
    gen = torch.Generator().manual_seed(0)
    with pytest.raises(ValueError, match="masks"):
        sample_candidates(masks[:, :, :-1], rig, boxes, 10, 0.05, gen)
    with pytest.raises(ValueError, match="masks"):
        sample_candidates(masks[:, :3], rig, boxes, 10, 0.05, gen)
    with pytest.raises(TypeError, match="masks"):
        sample_candidates(masks.float(), rig, boxes, 10, 0.05, gen)
    with pytest.raises(ValueError, match="boxes"):
        sample_candidates(masks, rig, boxes[:, 0], 10, 0.05, gen)
    with pytest.raises(ValueError, match="boxes"):
        sample_candidates(masks, rig, boxes.flip(1), 10, 0.05, gen)
    for bad in (0.0, -0.1, math.nan):
        with pytest.raises(ValueError, match="step_m"):
            sample_candidates(masks, rig, boxes, 10, bad, gen)
    with pytest.raises(ValueError, match="n_rays"):
        sample_candidates(masks, rig, boxes, 0, 0.05, gen)
    with pytest.raises(ValueError, match="sampler"):
        sample_candidates(masks, rig, boxes, 10, 0.05, gen, sampler="grid")
    with pytest.raises(ValueError, match="voxel_m"):
        sample_candidates(masks, rig, boxes, 10, 0.05, gen, sampler="hull", voxel_m=-1.0)
    with pytest.raises(TypeError, match="generator"):
        sample_candidates(masks, rig, boxes, 10, 0.05, "seed")
    with pytest.raises(ValueError, match="rays"):
        sample_candidates(masks, rig, boxes, 10, 0.05, gen, rays=ray_table(make_rig(3)))
    with pytest.raises(ValueError, match="max_steps"):
        sample_candidates(masks, rig, boxes, 10, 0.05, gen, max_steps=0)


# ---------------------------------------------------------------------- dense hull
def test_visual_hull_matches_loop_reference(dtype: torch.dtype, device: torch.device) -> None:
    masks, rig, _ = make_scene(frames=2, views=3, size=(30, 40), dtype=dtype, device=device)
    box = torch.tensor([[-0.4, -0.4, 0.6], [0.4, 0.35, 1.4]], dtype=dtype, device=device)
    hull = visual_hull(masks, rig, box, 0.1)
    assert isinstance(hull, Hull) and hull.occupied.shape == (2, 8, 8, 8)  # ceil(0.75 / 0.1) = 8
    looped = reference.visual_hull_loop(masks.cpu(), make_rig(3, (30, 40), dtype=dtype), box.cpu(), 0.1)
    assert (hull.occupied.cpu() != looped).sum() <= (0 if dtype == torch.float64 else 1)
    assert looped.any()


_HULL_CASES = ["mild", "folding", "near_and_behind", "sizes"]


def _hull_case(case: str) -> tuple[torch.Tensor, CameraRig, torch.Tensor]:
    """Masks (2, V, H, W) of two spheres (the second frame salted with isolated foreground pixels), their rig and a
    box, for one of ``_HULL_CASES``."""
    if case == "folding":  # Utrecht-like barrel distortion that folds before the image corners
        rig = make_rig(4, (48, 64), k1=-0.37, focal=49.0)
    elif case == "sizes":  # smaller cameras: their padding is not their own
        rig = make_rig(3, (60, 80), sizes=[(60, 80), (44, 70), (60, 52)])
    else:
        rig = make_rig(4, (48, 64))
    g = torch.Generator().manual_seed(11)
    masks = sphere_masks(rig, torch.tensor([[0.1, -0.1, 1.0], [0.0, 0.0, 1.2]], dtype=torch.float64),
                         torch.tensor([0.35, 0.5]))
    masks[1] |= torch.rand(masks[1].shape, generator=g) < 0.05
    box = torch.tensor([[-0.6, -0.7, 0.4], [0.7, 0.6, 1.7]], dtype=torch.float64)
    if case == "near_and_behind":  # a box holding camera 0: voxels right at and behind it
        c = rig.centers[0]
        box = torch.stack([c - 0.6, c + 0.6])
        masks[:] = True
    return masks, rig, box


@pytest.mark.parametrize("case", _HULL_CASES)
def test_coarse_to_fine_hull_equals_dense(case: str) -> None:
    # The coarse pass only settles what its bounds prove: the occupancy is the voxel-by-voxel one, exactly.
    masks, rig, box = _hull_case(case)
    dense = visual_hull(masks, rig, box, 0.03, coarse=1).occupied
    for coarse in (2, 8):
        assert torch.equal(visual_hull(masks, rig, box, 0.03, coarse=coarse).occupied, dense)
    assert dense.any() or case == "near_and_behind"
    with pytest.raises(ValueError, match="coarse"):
        visual_hull(masks, rig, box, 0.03, coarse=3)


@pytest.mark.parametrize("case", _HULL_CASES)
def test_voxel_table_hull_equals_the_visual_hull(case: str, device: torch.device) -> None:
    # The table looks up the same projection at the same voxel centres: the same voxels, every view or k of V.
    masks, rig, box = _hull_case(case)
    rig, masks, box = rig.to(device), masks.to(device), box.to(device)
    v = rig.num_views
    for need in (v, v - 1):
        table = voxel_table(rig, box, 0.03, min_views=need)
        for k in range(need, v + 1):
            hull = table.hull(masks, min_views=k)
            want = visual_hull(masks, rig, box, 0.03, min_views=k)
            assert torch.equal(hull.occupied, want.occupied) and torch.equal(hull.origin, want.origin)
            assert hull.voxel_m == want.voxel_m and (want.occupied.any() or case == "near_and_behind")
        # it keeps the voxels that all-foreground silhouettes would hold: those inside at least `need` images
        seen = visual_hull(torch.ones_like(masks[:1]), rig, box, 0.03, min_views=need).occupied.flatten()
        assert torch.equal(seen.nonzero()[:, 0], table.voxels)
    assert table.hull(masks[:0], min_views=v).occupied.shape == (0, *table.sizes)


def test_voxel_table_is_refused_where_it_does_not_hold_the_grid() -> None:
    rig = make_rig(3, (30, 40))
    masks = torch.ones(1, 3, 30, 40, dtype=torch.bool)
    box = torch.tensor([[-0.4, -0.4, 0.6], [0.4, 0.35, 1.4]], dtype=torch.float64)
    table = voxel_table(rig, box, 0.1, min_views=2)
    assert table.matches(rig, box, 0.1) and table.matches(rig, box.clone(), 0.1)
    moved = CameraRig(rig.K, rig.dist, rig.R, rig.t + 0.05, rig.image_size)
    assert not table.matches(moved, box, 0.1) and not table.matches(rig, box + 0.1, 0.1)
    assert not table.matches(rig, box, 0.05)
    with pytest.raises(ValueError, match="min_views"):
        table.hull(masks, min_views=1)  # voxels inside one view only were left out
    with pytest.raises(ValueError, match="masks"):
        table.hull(masks[:, :2])
    with pytest.raises(ValueError, match="voxel_m"):
        voxel_table(rig, box * 1000, 0.01)  # millimetres read as metres: a table of terabytes
    with pytest.raises(ValueError, match="box"):
        voxel_table(rig, box.flip(0), 0.1)
    with pytest.raises(TypeError, match="rig"):
        voxel_table("rig", box, 0.1)
    # table_bytes: the most the table holds (every voxel: V int32 pixels and an int64 index), before it is built
    full = voxel_table(rig, box, 0.1, min_views=1)
    assert table_bytes(rig, box, 0.1) == full.pixels.numel() * 4 + full.voxels.numel() * 8 == 8 * 8 * 8 * (3 * 4 + 8)
    with pytest.raises(ValueError, match="box"):
        table_bytes(rig, box[0], 0.1)
    with pytest.raises(ValueError, match="voxel_m"):
        table_bytes(rig, box, -0.1)


def test_visual_hull_of_a_sphere() -> None:
    # The hull of a sphere seen by 8 cameras contains the sphere and stays close to it.
    rig = make_rig(8, (90, 120))
    centre, radius = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), torch.tensor([0.3])
    masks = sphere_masks(rig, centre, radius)
    box = torch.tensor([[-0.5, -0.5, 0.5], [0.5, 0.5, 1.5]], dtype=torch.float64)
    hull = visual_hull(masks[0], rig, box, 0.025)
    c = hull.centres()
    dist = (c - centre[0]).norm(dim=-1)
    inside = dist < radius - 0.03
    assert hull.occupied[0][inside].all()  # contains the sphere (a margin for pixel rounding)
    assert not hull.occupied[0][dist > radius + 0.12].any()  # 8 views: the cone intersection is close
    bounds, nonempty = hull.bounds()
    assert nonempty.all() and ((bounds[0, 0] - (centre[0] - 0.3)).abs() < 0.06).all()
    assert hull.points().shape[1] == 3 and hull.points().shape[0] == int(hull.occupied.sum())


def test_hull_reprojection_matches_the_masks() -> None:
    rig = make_rig(6, (60, 80))
    masks = sphere_masks(rig, torch.tensor([[0.05, 0.0, 1.0]], dtype=torch.float64), torch.tensor([0.3]))
    hull = visual_hull(masks, rig, torch.tensor([[-0.5, -0.5, 0.5], [0.5, 0.5, 1.5]], dtype=torch.float64), 0.02)
    drawn = reproject_hull(hull, rig)
    assert drawn.shape == masks.shape
    # A convex object: the hull's cubes cover every silhouette, plus a band of about one pixel (a voxel's
    # footprint is ~0.5 px here and a centre may sit anywhere in its pixel); the circles are ~7 px in radius,
    # so that band alone costs ~20 % IoU.
    covered = (drawn & masks).flatten(2).sum(-1) / masks.flatten(2).sum(-1)
    iou = (drawn & masks).flatten(2).sum(-1) / (drawn | masks).flatten(2).sum(-1)
    assert (covered == 1).all() and (iou > 0.75).all(), (covered, iou)


def test_reprojected_voxel_covers_its_projected_corners() -> None:
    # One voxel near a camera covers a large rectangle: every pixel between its projected corners is drawn.
    rig = make_rig(2, (60, 80))
    centre = rig.centers[0] + 0.6 * rig.R[0, 2]  # 0.6 m in front of camera 0
    hull = Hull(torch.ones(1, 1, 1, 1, dtype=torch.bool), centre - 0.05, 0.1)
    drawn = reproject_hull(hull, rig)
    corners = centre + 0.05 * torch.tensor([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)],
                                           dtype=torch.float64)
    px = rig.project(corners)[0][0]  # (8, 2) in camera 0
    u0, u1 = math.ceil(float(px[:, 0].min())), math.floor(float(px[:, 0].max()))
    v0, v1 = math.ceil(float(px[:, 1].min())), math.floor(float(px[:, 1].max()))
    assert drawn[0, 0, v0:v1 + 1, u0:u1 + 1].all() and int(drawn[0, 0].sum()) == (u1 - u0 + 1) * (v1 - v0 + 1)


def test_empty_hull() -> None:
    rig = make_rig(3)
    hull = visual_hull(torch.zeros(3, 60, 80, dtype=torch.bool), rig,
                       torch.tensor([[-0.5, -0.5, 0.5], [0.5, 0.5, 1.5]], dtype=torch.float64), 0.1)
    assert not hull.occupied.any()
    bounds, nonempty = hull.bounds()
    assert not nonempty.any() and torch.isfinite(bounds).all()
    assert not reproject_hull(hull, rig).any()


def test_visual_hull_errors() -> None:
    masks, rig, boxes = make_scene(frames=1)
    with pytest.raises(ValueError, match="voxel_m"):
        visual_hull(masks, rig, boxes[0], 0.0)
    with pytest.raises(ValueError, match="box"):
        visual_hull(masks, rig, boxes, 0.1)
    with pytest.raises(ValueError, match="masks"):
        visual_hull(masks[..., :-2], rig, boxes[0], 0.1)
    with pytest.raises(TypeError, match="rig"):
        visual_hull(masks, "rig", boxes[0], 0.1)
    with pytest.raises(TypeError, match="hull"):
        reproject_hull(masks, rig)


def test_empty_batches_and_limb_lists_give_empty_results() -> None:
    # Found in review: B = 0 and L = 0 failed inside the sampler and the hull.
    masks, rig, boxes = make_scene(frames=1)
    for sampler in ("rays", "hull"):
        cand = sample_candidates(masks[:0], rig, boxes, 10, 0.05, 0, max_steps=7, sampler=sampler)
        assert cand.points.shape == (0, 2, 70, 3) and cand.valid.shape == (0, 2, 70)
        cand = sample_candidates(masks, rig, boxes[:0], 10, 0.05, 0, sampler=sampler)
        assert cand.points.shape == (1, 0, 10, 3) and cand.valid.shape == (1, 0, 10)
    hull = visual_hull(masks[:0], rig, boxes[0], 0.1)
    assert hull.occupied.shape == (0, 10, 10, 10)


def test_sampler_argument_errors_found_in_review() -> None:
    masks, rig, boxes = make_scene(frames=1)
    with pytest.raises(TypeError, match="generator"):
        sample_candidates(masks, rig, boxes, 10, 0.05, True)
    with pytest.raises(TypeError, match="rays"):
        sample_candidates(masks, rig, boxes, 10, 0.05, 0, rays="table")
    with pytest.raises(ValueError, match="max_steps"):
        sample_candidates(masks, rig, boxes, 10, 0.05, 0, max_steps=True)
    with pytest.raises(ValueError, match="step_m"):  # S ~ 2e9 steps per ray: a clear error, not an OOM kill
        sample_candidates(masks, rig, boxes, 10, 1e-9, 0)
    with pytest.raises(ValueError, match="voxel_m"):
        visual_hull(masks, rig, boxes[0], 1e-5)


def test_pick_valid_keeps_valid_first():
    g = torch.Generator().manual_seed(0)
    points = torch.arange(30, dtype=torch.float64).reshape(1, 1, 10, 3)
    valid = torch.tensor([[[False, True, False, True, True, False, False, False, False, True]]])
    p, v = pick_valid(points, valid, 6, g)
    assert v.tolist() == [[[True] * 4 + [False] * 2]]
    assert sorted(p[0, 0, :4, 0].tolist()) == [3.0, 9.0, 12.0, 27.0]


def test_pick_compact_takes_a_uniform_subset_per_group():
    g = torch.Generator().manual_seed(0)
    group = torch.tensor([2, 0, 2, 2, 0, 2, 2])  # group 1 has none, group 2 more than k
    points = torch.arange(21, dtype=torch.float64).reshape(7, 3)
    p, v = pick_compact(group, points, 3, 4, g, shape=(1, 3))
    assert p.shape == (1, 3, 4, 3) and v.tolist() == [[[True, True, False, False], [False] * 4, [True] * 4]]
    assert sorted(p[0, 0, :2, 0].tolist()) == [3.0, 12.0] and (p[0, 1] == 0).all()
    assert set(p[0, 2, :, 0].tolist()) <= {0.0, 6.0, 9.0, 15.0, 18.0}
    # Uniform: over many draws each of the five points of group 2 is kept 4/5 of the time.
    kept = torch.zeros(7)
    for _ in range(2000):
        p, _ = pick_compact(group, points, 3, 4, g)
        kept += torch.isin(points[:, 0], p[2, :, 0]).double()
    assert ((kept[[0, 2, 3, 5, 6]] / 2000 - 0.8).abs() < 0.03).all()


@pytest.mark.parametrize(("views", "min_views"), [(3, 1), (3, 2), (3, 3), (5, 2), (5, 4)])
def test_k_of_v_ray_sampler_matches_loop_reference(views: int, min_views: int) -> None:
    # k of V: a step is kept where at least min_views views (its own included) see foreground; view 2's
    # silhouette is cut in half, so fewer views keep more candidates, and every count is the loop's.
    masks, rig, boxes = make_scene(frames=2, views=views, size=(30, 40))
    masks[:, 2, :, :20] = False
    n_rays, step, n_steps = 8, 0.1, 11
    cand = sample_candidates(masks, rig, boxes, n_rays, step, torch.Generator().manual_seed(5), max_steps=n_steps,
                             min_views=min_views, rays=ray_table(rig))
    points, valid = reference.carve_rays_loop(masks, rig, boxes, n_rays, step, torch.Generator().manual_seed(5),
                                             n_steps, min_views=min_views)
    assert torch.equal(cand.valid, valid) and valid.any()
    assert_close(cand.points[valid], points[valid], atol=1e-9, rtol=0)
    every = sample_candidates(masks, rig, boxes, n_rays, step, torch.Generator().manual_seed(5), max_steps=n_steps)
    assert (cand.valid | ~every.valid).all() and (min_views == views) == torch.equal(cand.valid, every.valid)


@pytest.mark.parametrize("min_views", [1, 2])
def test_k_of_v_visual_hull_matches_loop_and_dense(min_views: int) -> None:
    masks, rig, _ = make_scene(frames=2, views=3, size=(30, 40))
    masks[:, 1, 10:] = False  # view 1 misses the lower part
    box = torch.tensor([[-0.4, -0.4, 0.6], [0.4, 0.35, 1.4]], dtype=torch.float64)
    hull = visual_hull(masks, rig, box, 0.1, min_views=min_views)
    looped = reference.visual_hull_loop(masks, rig, box, 0.1, min_views=min_views)
    assert torch.equal(hull.occupied, looped) and looped.any()
    assert torch.equal(visual_hull(masks, rig, box, 0.1, min_views=min_views, coarse=1).occupied, hull.occupied)
    assert hull.occupied.sum() > visual_hull(masks, rig, box, 0.1).occupied.sum()
    cand = sample_candidates(masks, rig, box[None], 10, 0.1, 0, sampler="hull", min_views=min_views)
    assert cand.valid.any()


def test_min_views_errors() -> None:
    masks, rig, boxes = make_scene(frames=1, views=3, size=(30, 40))
    for bad, error in ((0, ValueError), (4, ValueError), (2.5, TypeError), (True, TypeError)):
        with pytest.raises(error, match="min_views"):
            sample_candidates(masks, rig, boxes, 10, 0.05, 0, min_views=bad)
        with pytest.raises(error, match="min_views"):
            visual_hull(masks, rig, boxes[0], 0.1, min_views=bad)


def test_ray_table_of_another_rig_is_refused_and_hull_subsets_have_n() -> None:
    # Found in review: a table of other cameras of the same image size had been used silently (its walk
    # constants, not the rig's). The hull sampler with max_candidates gives N = max_candidates, as rays do.
    masks, rig, boxes = make_scene(frames=1, views=3, size=(30, 40))
    moved = CameraRig(rig.K, rig.dist, rig.R, rig.t + 0.05, rig.image_size)
    with pytest.raises(ValueError, match="rays"):
        sample_candidates(masks, rig, boxes, 10, 0.05, 0, rays=ray_table(moved))
    same = CameraRig(rig.K.clone(), rig.dist.clone(), rig.R.clone(), rig.t.clone(), rig.image_size)
    assert sample_candidates(masks, rig, boxes, 10, 0.05, 0, rays=ray_table(same)).valid.any()
    for sampler in ("rays", "hull"):
        cand = sample_candidates(masks, rig, boxes, 10, 0.05, 0, sampler=sampler, max_candidates=5000)
        assert cand.points.shape[2] == cand.valid.shape[2] == 5000 and cand.valid.any()
        assert torch.equal(cand.valid, torch.arange(5000) < cand.valid.sum(-1, keepdim=True))  # valid ones first


# ---------------------------------------------------------------------- self-occlusion
def test_hull_contains_and_hidden_views_match_loops() -> None:
    rig = make_rig(4, (60, 80))
    masks = sphere_masks(rig, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), torch.tensor([0.3]))
    hull = visual_hull(masks, rig, torch.tensor([[-0.6, -0.6, 0.4], [0.6, 0.6, 1.6]], dtype=torch.float64), 0.05)
    g = torch.Generator().manual_seed(3)
    points = torch.rand(1, 60, 3, generator=g, dtype=torch.float64) * 1.6 - 0.8 + torch.tensor([0.0, 0.0, 1.0])
    ijk = ((points - hull.origin) / hull.voxel_m).floor().long()
    sizes = torch.tensor(hull.occupied.shape[1:])
    inside = ((ijk >= 0) & (ijk < sizes)).all(-1)[0]
    want = torch.tensor([bool(hull.occupied[(0, *ijk[0, i].tolist())]) if inside[i] else False for i in range(60)])
    assert torch.equal(hull.contains(points)[0], want) and want.any() and (~want).any()
    hidden = hidden_views(hull, rig, points, clearance_m=0.1, reach_m=1.2)
    loop = reference.hidden_views_loop(hull.occupied, hull.origin, hull.voxel_m, rig.centers, points, 0.1, 1.2)
    assert torch.equal(hidden, loop) and hidden.any() and (~hidden).any()
    # A point just behind the sphere as camera 0 sees it is hidden in view 0, not in the view facing it.
    behind = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) - 0.45 * (rig.centers[0] - torch.tensor(
        [0.0, 0.0, 1.0], dtype=torch.float64)).div(3.0)
    seen = hidden_views(hull, rig, behind[None, None], clearance_m=0.1)[0, 0]
    assert bool(seen[0]) and not bool(seen[2])
    with pytest.raises(ValueError, match="points"):
        hidden_views(hull, rig, points[0], clearance_m=0.1)
    with pytest.raises(ValueError, match="clearance_m"):
        hidden_views(hull, rig, points, clearance_m=-1.0)


def test_per_frame_keys_make_each_frames_candidates_its_own() -> None:
    # Issue 18 item 6: with one generator per call a frame's candidates depended on its batch; with per-frame keys
    # a frame gets the same candidates alone or with others, in any order, for both samplers.
    masks, rig, boxes = make_scene(frames=3, views=3, size=(30, 40))
    keys = torch.tensor([11, 22, 33])
    for sampler, extra in (("rays", {"max_candidates": 40}), ("rays", {}), ("hull", {"max_candidates": 40})):
        batch = sample_candidates(masks, rig, boxes, 8, 0.1, keys, sampler=sampler, max_steps=9, **extra)
        assert batch.valid.sum() > 20
        for order in ([1], [2, 0]):
            part = sample_candidates(masks[order], rig, boxes, 8, 0.1, keys[order], sampler=sampler, max_steps=9,
                                     **extra)
            assert torch.equal(part.valid, batch.valid[order]) and torch.equal(part.points, batch.points[order])
    with pytest.raises(ValueError, match="generator"):
        sample_candidates(masks, rig, boxes, 8, 0.1, keys[:2])
    with pytest.raises(TypeError, match="generator"):
        sample_candidates(masks, rig, boxes, 8, 0.1, keys.int())


def test_the_padded_layout_is_refused_before_it_is_allocated() -> None:
    # Issue 18 item 2: boxes kilometres across (millimetres read as metres) had asked for 8 GB here.
    masks, rig, boxes = make_scene(frames=2, views=3, size=(30, 40))
    huge = boxes * 1000
    with pytest.raises(ValueError, match=r"GiB.*millimetres"):
        sample_candidates(masks, rig, huge, 5000, 0.05, 0)
    assert sample_candidates(masks, rig, huge, 50, 0.05, 0, max_candidates=16).valid.shape == (2, 2, 16)
    with pytest.raises(ValueError, match="GiB of occupancy"):
        visual_hull(masks, rig, huge[0], 0.05)


def test_hull_contains_is_false_for_nan_and_far_points_and_the_hull_sampler_keys_by_lattice() -> None:
    # Found in review: NaN or far points had given an index of -2^63 in Hull.contains; the hull sampler's grid had
    # followed the batch's boxes, so a frame's hull candidates had depended on its batch.
    masks, rig, boxes = make_scene(frames=2, views=3, size=(30, 40))
    hull = visual_hull(masks, rig, torch.tensor([[-0.5, -0.5, 0.5], [0.5, 0.5, 1.5]], dtype=torch.float64), 0.1)
    odd = torch.tensor([[[0.0, 0.0, math.nan], [1e30, 0.0, 1.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    assert hull.contains(odd.expand(2, -1, -1))[:, :2].tolist() == [[False, False], [False, False]]
    keys = torch.tensor([5, 6])
    shifted = torch.stack([boxes, boxes + torch.tensor([0.13, 0.0, 0.0], dtype=boxes.dtype)])  # (B, L, 2, 3)
    both = sample_candidates(masks, rig, shifted, 8, 0.1, keys, sampler="hull", max_candidates=30)
    alone = sample_candidates(masks[:1], rig, shifted[:1], 8, 0.1, keys[:1], sampler="hull", max_candidates=30)
    assert both.valid[0].sum() > 10 and torch.equal(both.points[0], alone.points[0])
