"""limbtorch.tracking: body model, rotations, evidence, particle belief propagation (against brute force)."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import pytest
import torch

import limbtorch as lt
from limbtorch import tracking
from limbtorch.body import LIMB_NAMES, limb_endpoints, limb_poses
from limbtorch.synthetic.scene import make_rig

from .conftest import assert_close

_CHAIN = ("torso", "left_thigh", "left_calf", "head")  # torso -> thigh -> calf, torso -> head


@pytest.fixture(scope="module")
def joints() -> torch.Tensor:
    cap = lt.synthetic.make_capture(frames=60, views=2, size=(24, 32), seed=1, background_frames=0)
    return cap.joints.float()  # (T, J, 3) in JOINT_NAMES order


@pytest.fixture(scope="module")
def model(joints):
    return tracking.fit_body_model(joints[:50])


def _true_particles(model, joints):
    poses = limb_poses(joints, model.parts)
    return tracking.Particles(poses.centre[..., None, :], poses.rotation[..., None, :, :])  # (T, P, 1, ...)


def test_fit_body_model_tree_anchors_and_prior(model, joints):
    parts = model.parts
    parent = {parts[p]: (parts[q] if q >= 0 else None) for p, q in enumerate(model.parent)}
    assert parent == {"head": "torso", "left_upper_arm": "torso", "right_upper_arm": "torso",
                      "left_lower_arm": "left_upper_arm", "right_lower_arm": "right_upper_arm",
                      "left_calf": "left_thigh", "right_calf": "right_thigh", "left_thigh": "torso",
                      "right_thigh": "torso", "torso": None}
    assert model.depth == (1, 1, 1, 2, 2, 2, 2, 1, 1, 0)
    # A limb's proximal joint sits on its axis, half a length behind the centre (the frame is built from it).
    limb_rows = [p for p in range(model.num_parts) if model.parent[p] >= 0]
    expected = torch.zeros(len(limb_rows), 3)
    expected[:, 2] = -model.length[limb_rows] / 2
    assert_close(model.anchor_child[limb_rows], expected, atol=1e-3, rtol=0)
    # Parent and child place each training joint within a few mm of the truth (rigid synthetic skeleton).
    truth = _true_particles(model, joints)
    c, r = truth.centre[:, :, 0], truth.rotation[:, :, 0]  # (T, P, 3), (T, P, 3, 3)
    par = torch.tensor(model.parent).clamp_min(0)
    from_parent = c[:, par] + torch.einsum("tpij,pj->tpi", r[:, par], model.anchor_parent)
    from_child = c + torch.einsum("tpij,pj->tpi", r, model.anchor_child)
    gap = (from_parent - from_child).norm(dim=-1)[:, limb_rows]
    assert gap.max() < 0.02, gap.max()
    assert (model.joint_sigma_m[limb_rows] >= 0.04).all()
    assert model.relative.shape[:2] == (10, 50) and model.box.shape == (10, 2, 3)
    root = parts.index("torso")
    assert_close(model.relative[root], torch.eye(3).expand(50, 3, 3))
    rel = model.relative[parts.index("left_calf")]  # R_thigh^T R_calf of the training frames
    assert_close(r[:50, parts.index("left_thigh")] @ rel, r[:50, parts.index("left_calf")], atol=1e-5, rtol=0)


def test_fit_body_model_errors(joints):
    with pytest.raises(ValueError, match="root"):
        tracking.fit_body_model(joints, ("head", "left_calf"))
    with pytest.raises(ValueError, match="joints"):
        tracking.fit_body_model(joints[:, :5])
    with pytest.raises(TypeError, match="joints"):
        tracking.fit_body_model(joints.long())
    with pytest.raises(TypeError, match="joints"):
        tracking.fit_body_model(joints.numpy())


def test_endpoints_and_keypoints_on_true_poses(model, joints):
    truth = _true_particles(model, joints)
    ends = model.endpoints(truth.centre, truth.rotation)[:, :, 0]  # (T, P, 2, 3)
    assert_close(ends, limb_endpoints(joints, model.parts), atol=2e-3, rtol=0)  # median lengths, rigid body
    kp, mask = model.keypoints(truth.centre, truth.rotation)  # (T, P, 1, K, 3), (P, K)
    torso = model.parts.index("torso")
    assert mask[torso].sum() == 2 + 5 and mask[model.parts.index("left_calf")].sum() == 2
    named = limb_endpoints(joints, ["left_upper_arm", "left_thigh"])[:, :, 0]  # shoulder, hip (T, 2, 3)
    got = kp[:, torso, 0][:, mask[torso]]  # (T, 7, 3): pelvis, neck, then the children's joints
    for point in named.unbind(1):
        assert (got - point[:, None]).norm(dim=-1).min(-1).values.max() < 0.02


def test_rotations(device, dtype):
    gen = torch.Generator(device=device).manual_seed(0)
    like = torch.zeros((), device=device, dtype=dtype)
    rot = tracking.random_rotations((500,), gen, like=like)
    eye = torch.eye(3, device=device, dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    assert_close(rot.transpose(-1, -2) @ rot, eye.expand(500, 3, 3), atol=tol, rtol=0)
    assert_close(torch.linalg.det(rot), torch.ones(500, device=device, dtype=dtype), atol=tol, rtol=0)
    assert rot[:, :, 2].mean(0).norm() < 0.15  # uniform axes: mean near 0 (1/sqrt(500) scale)
    again = tracking.random_rotations((500,), torch.Generator(device=device).manual_seed(0), like=like)
    assert torch.equal(rot, again)

    axis = torch.tensor([[0.0, 0.0, 2.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]], device=device, dtype=dtype)
    ref = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], device=device, dtype=dtype)
    built = tracking.rotations_from_axes(axis, ref)  # first reference is parallel to its axis: a fallback
    assert_close(built[..., 2], torch.nn.functional.normalize(axis, dim=-1))
    assert_close(built.transpose(-1, -2) @ built, eye.expand(3, 3, 3), atol=tol, rtol=0)
    assert_close(torch.linalg.det(built), torch.ones(3, device=device, dtype=dtype), atol=tol, rtol=0)
    assert built[2, 0, 0] > 0.99  # e1 follows the reference where it can

    assert_close(tracking.perturb_rotations(rot, 0.0, gen), rot)
    moved = tracking.perturb_rotations(rot, 0.1, gen)
    angle = torch.arccos(((rot.transpose(-1, -2) @ moved).diagonal(0, -2, -1).sum(-1) - 1).clamp(-2, 2) / 2)
    # |w| of a 3D Gaussian of std s has mean 2 s sqrt(2 / pi) = 0.160 for s = 0.1
    assert abs(angle.mean().item() - 0.2 * math.sqrt(2 / math.pi)) < 0.01


def _coverage_loop(masks, rig, segments, samples):
    b, n = segments.shape[:2]
    out = torch.zeros(b, n, dtype=segments.dtype)
    h, w = masks.shape[-2:]
    for i in range(b):
        for j in range(n):
            hits = 0
            for k in range(samples):
                t = k / (samples - 1)
                p = segments[i, j, 0] + t * (segments[i, j, 1] - segments[i, j, 0])
                pix, _, valid = rig.project(p[None].to(rig.dtype))  # (V, 1, 2)
                for v in range(rig.num_views):
                    if valid[v, 0]:
                        col, row = (int(torch.round(x)) for x in pix[v, 0])
                        hits += int(masks[i, v, min(max(row, 0), h - 1), min(max(col, 0), w - 1)])
            out[i, j] = hits / (samples * rig.num_views)
    return out


def test_silhouette_coverage_matches_loop_and_bounds():
    rig = make_rig(3, (24, 32))
    gen = torch.Generator().manual_seed(0)
    masks = torch.rand(2, 3, 24, 32, generator=gen) > 0.5
    seg = torch.randn(2, 5, 2, 3, generator=gen, dtype=torch.float64) * 0.5 + torch.tensor([0.0, 0.0, 1.0],
                                                                                           dtype=torch.float64)
    seg[0, 0] = torch.tensor([[50.0, 0.0, 1.0], [51.0, 0.0, 1.0]])  # far outside every view
    got = tracking.silhouette_coverage(masks, rig, seg, samples=4)
    assert_close(got, _coverage_loop(masks, rig, seg, 4))
    assert got[0, 0] == 0
    full = tracking.silhouette_coverage(torch.ones_like(masks), rig, seg, samples=4)
    assert ((full > 0) | (got == 0)).all() and full.max() == 1.0
    with pytest.raises(ValueError, match="masks"):
        tracking.silhouette_coverage(masks[:, :2], rig, seg)
    with pytest.raises(ValueError, match="segments"):
        tracking.silhouette_coverage(masks, rig, seg[..., :2])
    with pytest.raises(TypeError, match="masks"):
        tracking.silhouette_coverage(masks.to(torch.uint8), rig, seg)


@pytest.fixture(scope="module")
def small_detector():
    cap = lt.synthetic.make_capture(frames=24, views=4, size=(72, 96), seed=0, background_frames=8)
    config = lt.DetectorConfig(n_rays=300, max_candidates=128, top_k=4, crop_size_px=(6, 6), background_per_frame=4)
    return cap, lt.Detector.fit(cap, range(20), config, progress=False)


def test_score_limbs_matches_detector_score(small_detector):
    cap, det = small_detector
    frames = cap.frames([21, 22])
    centre = limb_poses(cap.joints[[21, 22]].float(), det.limbs).centre  # (B, L, 3)
    gen = torch.Generator().manual_seed(0)
    pos = centre[:, :, None] + 0.1 * torch.randn(2, len(det.limbs), 6, 3, generator=gen)  # (B, L, 6, 3)
    pos[0, 0, 0] = torch.tensor([40.0, 0.0, 1.0])  # outside every view
    got = tracking.score_limbs(det, frames, pos)  # (B, L, 6)
    want = torch.stack([det.score(frames, n, pos[:, i]) for i, n in enumerate(det.limbs)], 1)
    finite = torch.isfinite(want)
    assert not finite[0, 0, 0] and got[0, 0, 0] == -1e6
    torch.testing.assert_close(got[finite].double(), want[finite].double(), rtol=1e-4, atol=1e-2)
    with pytest.raises(ValueError, match="positions"):
        tracking.score_limbs(det, frames, pos[:, :3])
    with pytest.raises(ValueError, match="positions"):  # one (V, 3, H, W) frame is B = 1, the positions B = 2
        tracking.score_limbs(det, frames[0], pos)
    with pytest.raises(ValueError, match="frames"):
        tracking.score_limbs(det, frames[:, :2], pos)
    with pytest.raises(TypeError, match="positions"):
        tracking.score_limbs(det, frames, pos.numpy())


def _chain_model(joints):
    return tracking.fit_body_model(joints[:50].double(), _CHAIN)


def _random_problem(model, joints, s, seed, dtype=torch.float64):
    gen = torch.Generator().manual_seed(seed)
    truth = _true_particles(model, joints[[55]].to(dtype))  # (1, P, 1, ...)
    centre = truth.centre.expand(2, -1, s, -1).to(dtype) + 0.05 * torch.randn(2, model.num_parts, s, 3,
                                                                                generator=gen, dtype=dtype)
    rot = tracking.perturb_rotations(truth.rotation.expand(2, -1, s, -1, -1).to(dtype), 0.3, gen)
    phi = torch.randn(2, model.num_parts, s, generator=gen, dtype=dtype)
    q = torch.randn(2, model.num_parts, s, generator=gen, dtype=dtype)
    return tracking.Particles(centre, rot), phi, q


def _brute_force(model, particles, phi, q, drop: tuple[int, int] | None = None):
    """Exact log marginals of the discrete MRF over particle indices; ``drop`` = (child, side): cut that joint and
    keep only the side (0: the parent's, 1: the child's subtree)."""
    p_count, s = phi.shape[-2:]
    var = model.joint_sigma_m.double() ** 2
    out = torch.full((phi.shape[0], p_count, s), -math.inf, dtype=torch.float64)

    def subtree(c):
        return {c} | {d for k in range(p_count) if model.parent[k] == c for d in subtree(k)}

    keep = set(range(p_count))
    if drop is not None:
        keep = subtree(drop[0]) if drop[1] == 1 else keep - subtree(drop[0])
    for b in range(phi.shape[0]):
        for combo in itertools.product(range(s), repeat=p_count):
            total = sum(float(phi[b, p, combo[p]] - q[b, p, combo[p]]) for p in keep)
            for c in keep:
                par = model.parent[c]
                if par < 0 or par not in keep:
                    continue
                jp = particles.centre[b, par, combo[par]] + particles.rotation[b, par, combo[par]] @ \
                    model.anchor_parent[c].to(phi)
                jc = particles.centre[b, c, combo[c]] + particles.rotation[b, c, combo[c]] @ \
                    model.anchor_child[c].to(phi)
                total += float(-(jp - jc).square().sum() / (2 * var[c]))
            for p in keep:
                out[b, p, combo[p]] = torch.logaddexp(out[b, p, combo[p]], torch.tensor(total, dtype=torch.float64))
    return out.log_softmax(-1)


def test_belief_propagation_matches_brute_force(joints):
    model = _chain_model(joints)
    assert model.parent == (-1, 0, 1, 0)
    particles, phi, q = _random_problem(model, joints, 3, seed=0)
    log_w, cavity = tracking.belief_propagation(model, particles, phi, q)
    assert log_w.shape == (2, 4, 3) and cavity.shape == (2, 2, 4, 3)
    assert_close(log_w, _brute_force(model, particles, phi, q), atol=1e-9, rtol=1e-9)
    calf, thigh = model.parts.index("left_calf"), model.parts.index("left_thigh")
    # c -> parent sends with c's subtree alone; parent -> c with everything but c's subtree.
    assert_close(cavity[:, 1, calf], _brute_force(model, particles, phi, q, (calf, 1))[:, calf], atol=1e-9, rtol=0)
    assert_close(cavity[:, 1, thigh], _brute_force(model, particles, phi, q, (thigh, 1))[:, thigh], atol=1e-9,
                 rtol=0)
    assert_close(cavity[:, 0, thigh], _brute_force(model, particles, phi, q, (thigh, 0))[:, 0], atol=1e-9, rtol=0)
    assert_close(cavity[:, 0, calf], _brute_force(model, particles, phi, q, (calf, 0))[:, thigh], atol=1e-9, rtol=0)


def test_kernel_log_density_matches_formula(joints):
    model = _chain_model(joints)
    particles, _, _ = _random_problem(model, joints, 4, seed=1)
    got = tracking.kernel_log_density(model, particles, 0.05)  # (2, P, 4)
    kp, mask = model.keypoints(particles.centre, particles.rotation)
    for p in range(model.num_parts):
        pts = kp[:, p][:, :, mask[p]]  # (2, S, k, 3)
        d2 = (pts[:, :, None] - pts[:, None]).square().sum(-1).mean(-1)  # (2, S, S)
        want = torch.logsumexp(-d2 / (2 * 0.05**2), -1) - math.log(4)
        assert_close(got[:, p], want)


def test_resample_draws_from_beliefs_and_messages(joints):
    model = replace(_chain_model(joints), joint_sigma_m=torch.zeros(4, dtype=torch.float64))
    particles, phi, q = _random_problem(model, joints, 5, seed=2)
    log_w, cavity = tracking.belief_propagation(model, particles, phi, q)
    gen = torch.Generator().manual_seed(0)
    copies = tracking.resample(model, particles, log_w, cavity, gen, position_sigma_m=0.0, rotation_sigma_rad=0.0,
                               message_share=0.0)
    assert copies.centre.shape == (2, 4, 5, 3) and copies.rotation.shape == (2, 4, 5, 3, 3)
    dist = (copies.centre[:, :, :, None] - particles.centre[:, :, None]).norm(dim=-1)  # (2, P, S_new, S_old)
    assert (dist.min(-1).values < 1e-12).all()  # every new particle is an old one of the same part
    msgs = tracking.resample(model, particles, log_w, cavity, gen, position_sigma_m=0.0, rotation_sigma_rad=0.0,
                             message_share=1.0)
    calf, thigh = model.parts.index("left_calf"), model.parts.index("left_thigh")
    knee_new = msgs.centre[:, calf] + msgs.rotation[:, calf] @ model.anchor_child[calf]  # (2, S, 3)
    knee_old = particles.centre[:, thigh] + particles.rotation[:, thigh] @ model.anchor_parent[calf]
    assert ((knee_new[:, :, None] - knee_old[:, None]).norm(dim=-1).min(-1).values < 1e-9).all()
    eye = torch.eye(3, dtype=torch.float64).expand(2, 4, 5, 3, 3)
    assert_close(msgs.rotation.transpose(-1, -2) @ msgs.rotation, eye, atol=1e-9, rtol=0)
    again = tracking.resample(model, particles, log_w, cavity, torch.Generator().manual_seed(0),
                              position_sigma_m=0.0, rotation_sigma_rad=0.0, message_share=0.0)
    assert torch.equal(again.centre, copies.centre)


def test_uniform_particles_inside_boxes(model):
    p = tracking.uniform_particles(model, (2, 3), 7, torch.Generator().manual_seed(0))
    assert p.centre.shape == (2, 3, 10, 7, 3) and p.rotation.shape == (2, 3, 10, 7, 3, 3)
    lo, hi = model.box[:, None, 0], model.box[:, None, 1]
    assert ((p.centre >= lo) & (p.centre <= hi)).all()


def test_run_particle_bp_converges_with_exact_evidence(model, joints, device):
    # Evidence peaked at the true endpoints: from uniform particles, belief means approach the truth.
    m = model.to(device)
    truth = limb_endpoints(joints[[55]], m.parts).to(device)  # (1, P, 2, 3)

    def evidence(p):
        ends = m.endpoints(p.centre, p.rotation)  # (1, R, P, S, 2, 3)
        return -(ends - truth[:, None, :, None]).square().sum((-2, -1)) / (2 * 0.05**2)

    init = tracking.uniform_particles(m, (1, 2), 48, torch.Generator(device=device).manual_seed(0))
    gen = torch.Generator(device=device).manual_seed(1)
    _, log_w, hist = tracking.run_particle_bp(m, init, evidence, iterations=10, generator=gen)
    assert hist.shape == (10, 1, 2, 10, 2, 3) and log_w.shape == (1, 2, 10, 48)
    err = (hist - truth[None, :, None]).norm(dim=-1).mean((-2, -1))  # (I, 1, 2)
    assert err[0].min() > 0.1 and err[-1].max() < 0.05, err[:, 0]
    torch.testing.assert_close(log_w.exp().sum(-1), torch.ones(1, 2, 10, device=device))
    again = tracking.run_particle_bp(m, init, evidence, iterations=10,
                                     generator=torch.Generator(device=device).manual_seed(1))[2]
    assert torch.equal(again, hist)


def test_default_parts_are_the_ten_limbs(model):
    assert model.parts == LIMB_NAMES and model.num_parts == 10


def test_review_findings_sizes_empty_sets_and_dead_parts(joints, small_detector):
    rig = make_rig(3, (24, 32))
    seg = torch.zeros(2, 5, 2, 3, dtype=torch.float64)
    with pytest.raises(ValueError, match="masks"):  # half-size masks had given coverage 0
        tracking.silhouette_coverage(torch.ones(2, 3, 12, 16, dtype=torch.bool), rig, seg)
    assert tracking.silhouette_coverage(torch.ones(2, 3, 24, 32, dtype=torch.bool), rig, seg[:, :0]).shape == (2, 0)
    cap, det = small_detector
    assert tracking.score_limbs(det, cap.frames([21]), torch.zeros(1, len(det.limbs), 0, 3)).shape == (1, 7, 0)
    m = _chain_model(joints)
    particles, phi, q = _random_problem(m, joints, 6, 0)
    with pytest.raises(ValueError, match="bandwidth_m"):
        tracking.kernel_log_density(m, particles, 0.0)
    phi[:, 1] = -math.inf  # one part outside a view for every particle: had made every message NaN
    log_w, cavity = tracking.belief_propagation(m, particles, phi, q)
    assert torch.isfinite(log_w).all() and torch.isfinite(cavity).all()
    with pytest.raises(ValueError, match="iterations"):
        tracking.run_particle_bp(m, particles, lambda p: phi, iterations=0, generator=None)
    with pytest.raises(ValueError, match="joint_sigma_m"):
        tracking.fit_body_model(joints[:50].double(), joint_sigma_m=math.nan)
    with pytest.raises(ValueError, match="max_relative"):
        tracking.fit_body_model(joints[:50].double(), max_relative=0)
    with pytest.raises(ValueError, match="joints"):
        tracking.fit_body_model(joints[:0].double())
