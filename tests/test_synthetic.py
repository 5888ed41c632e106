"""Tests for limbtorch.synthetic: the built-in capture, its renderer, cameras, walk and CLI (small sizes)."""

from __future__ import annotations

import math

import pytest
import torch

from limbtorch import body
from limbtorch.capture import Capture
from limbtorch.synthetic import make_capture, make_rig, sample_subject, walk_circle
from limbtorch.synthetic.render import intersect_rounded_cones, pixel_rays, trace
from limbtorch.synthetic.subject import PART_NAMES, body_parts, foot_spheres

SIZE = (120, 160)


@pytest.fixture(scope="module")
def cap():
    return make_capture(frames=5, views=3, size=SIZE, seed=0, background_frames=4)


@pytest.fixture(scope="module")
def clean():
    """No sensor noise: frames equal the empty room exactly where the person is not."""
    return make_capture(frames=3, views=2, size=SIZE, seed=1, background_frames=1, noise_sigma=0.0)


def test_capture_shapes(cap):
    assert isinstance(cap, Capture) and len(cap) == 5
    frames = cap.frames(slice(0, 2))
    assert frames.shape == (2, 3, 3, *SIZE) and frames.dtype == torch.uint8
    assert cap.background().shape == (4, 3, 3, *SIZE)
    assert cap.joints.shape == (5, len(body.JOINT_NAMES), 3) and cap.joints.dtype == torch.float64
    assert cap.joint_names == body.JOINT_NAMES and cap.fps == 25.0
    masks = cap.true_masks([0, 4])
    assert masks.shape == (2, 3, *SIZE) and masks.dtype == torch.bool
    parts = cap.true_parts(1)
    assert parts.shape == (1, 3, *SIZE) and parts.dtype == torch.int8
    assert cap.toes.shape == (5, 2, 3) and cap.part_names == PART_NAMES
    assert cap.frames([]).shape == (0, 3, 3, *SIZE) and cap.true_masks([]).shape == (0, 3, *SIZE)


def test_person_is_seen_with_parts(cap):
    parts = cap.true_parts(list(range(5)))  # (B, V, H, W)
    masks = parts >= 0
    area = masks.float().mean((-1, -2))
    assert (area > 0.005).all() and (area < 0.3).all()  # a person, not an empty or filled frame
    seen = set(parts.unique().tolist()) - {-1}
    for name in ("head", "torso", "left_calf", "right_calf", "left_lower_arm", "right_lower_arm"):
        assert PART_NAMES.index(name) in seen, name


def test_true_limbs_follow_parts(cap):
    parts = cap.true_parts([0, 3])
    limbs = cap.true_limbs([0, 3])
    assert limbs.shape == parts.shape and limbs.dtype == torch.int8
    assert torch.equal(limbs >= 0, parts >= 0)
    head = parts == PART_NAMES.index("head")
    assert (limbs[head] == body.LIMB_NAMES.index("head")).all()
    foot = parts == PART_NAMES.index("left_foot")
    assert (limbs[foot] == body.LIMB_NAMES.index("left_calf")).all()
    assert set(limbs.unique().tolist()) - {-1} <= set(range(len(body.LIMB_NAMES)))


def test_deterministic_and_batch_independent(cap):
    again = make_capture(frames=5, views=3, size=SIZE, seed=0, background_frames=4)
    assert torch.equal(cap.frames(list(range(5))), again.frames(list(range(5))))
    assert torch.equal(cap.background(), again.background())
    assert torch.equal(cap.joints, again.joints)
    one_by_one = torch.cat([again.frames(i) for i in (3, 1, 4)])
    assert torch.equal(cap.frames([3, 1, 4]), one_by_one)
    assert torch.equal(cap.true_masks([2, 0]), torch.cat([again.true_masks(2), again.true_masks(0)]))


def test_seeds_are_different_people():
    a, b = sample_subject(0), sample_subject(1)
    assert a != b and sample_subject(0) == a
    heights = torch.tensor([sample_subject(s).height_m for s in range(20)])
    assert heights.min() >= 1.75 * 0.9 - 1e-9 and heights.max() <= 1.75 * 1.1 + 1e-9  # +-10 %
    assert heights.std() > 0.03
    assert len({sample_subject(s).shirt for s in range(10)}) == 10
    assert len({sample_subject(s).skin for s in range(10)}) == 10
    x = make_capture(frames=1, views=1, size=SIZE, seed=0, background_frames=0)
    y = make_capture(frames=1, views=1, size=SIZE, seed=5, background_frames=0)
    assert not torch.equal(x.frames(0), y.frames(0)) and not torch.equal(x.joints, y.joints)


def test_projected_joints_fall_in_true_masks(cap):
    # Every joint lies inside the body's volume (head top and nose just under the surface), so its projection
    # falls on the person in every view, occluded or not; 1 px of slack for rounding to the pixel grid.
    masks = cap.true_masks(list(range(5)))  # (B, V, H, W)
    grown = torch.nn.functional.max_pool2d(masks.float(), 3, stride=1, padding=1) > 0
    pixels, _, valid = cap.rig.project(cap.joints)  # (B, V, J, 2)
    uv = pixels.round().long()
    b, v, j = valid.shape
    bi = torch.arange(b)[:, None, None].expand(b, v, j)
    vi = torch.arange(v)[None, :, None].expand(b, v, j)
    hit = grown[bi, vi, uv[..., 1].clamp(0, SIZE[0] - 1), uv[..., 0].clamp(0, SIZE[1] - 1)]
    assert valid.float().mean() > 0.99
    assert hit[valid].all()


def test_true_masks_equal_difference_to_background(clean):
    frames = clean.frames(list(range(3)))  # (B, V, 3, H, W)
    empty = clean.background()  # (1, V, 3, H, W): the same room, no noise
    differs = (frames != empty).any(2)  # (B, V, H, W)
    masks = clean.true_masks(list(range(3)))
    assert not (differs & ~masks).any()  # outside the person: exactly the empty room
    assert (differs[masks]).float().mean() > 0.99  # the person's colours differ from the room's
    assert torch.equal(clean.clean_background(), empty[0])


def test_true_masks_against_the_clean_room_with_noise(cap):
    frames = cap.frames([0, 1]).float()
    diff = (frames - cap.clean_background().float()).abs().amax(2)  # (B, V, H, W)
    masks = cap.true_masks([0, 1])
    assert diff[~masks].max() <= 12  # sensor noise only (sigma 2, +-6 sigma)
    assert (diff[masks] > 12).float().mean() > 0.9


def test_sensor_noise_statistics():
    quiet = make_capture(frames=1, views=1, size=SIZE, seed=2, background_frames=2, noise_sigma=0.0)
    noisy = make_capture(frames=1, views=1, size=SIZE, seed=2, background_frames=40, noise_sigma=2.0)
    diff = noisy.background().float() - quiet.background()[:1].float()  # (T, V, 3, H, W)
    inner = diff[..., 5:-5, 5:-5]
    assert abs(inner.mean().item()) < 0.05
    assert 1.8 < inner.std().item() < 2.2  # sigma = 2 levels (rounded Gaussian)
    # Noise is independent between frames at a pixel.
    corr = torch.corrcoef(inner[:, 0, 0].reshape(40, -1).T[:500].T)
    assert (corr - torch.eye(40)).abs().max() < 0.25


def test_illumination_drift_changes_brightness():
    steady = make_capture(frames=130, views=1, size=(30, 40), seed=0, background_frames=0, noise_sigma=0.0)
    drift = make_capture(frames=130, views=1, size=(30, 40), seed=0, background_frames=0, noise_sigma=0.0,
                         illumination_drift=0.1)
    a, b = steady.frames([0, 125]).float(), drift.frames([0, 125]).float()
    assert torch.equal(a[0], b[0])  # sin(0) = 0
    assert b[1].mean() > a[1].mean() * 1.05  # 5 s into a 20 s cycle: +10 %


def test_rig_conventions():
    rig = make_rig(4, (480, 640))
    assert rig.num_views == 4 and rig.sizes == ((480, 640),) * 4
    hfov = 2 * torch.atan(320 / rig.K[:, 0, 0]).rad2deg()
    assert ((hfov - 60).abs() < 1.5).all()  # ~60 degrees horizontal field of view
    assert ((rig.dist[:, 0] + 0.1).abs() < 0.02).all()  # k1 ~ -0.1
    centres = rig.centers
    assert ((centres[:, 2] > 1.8) & (centres[:, :2].norm(dim=-1) > 4)).all()  # above head height, on a ring
    pts = torch.tensor([[0.0, 0.0, 0.9], [0.0, 0.0, 0.0], [0.0, 0.0, 1.7]], dtype=torch.float64)
    pix, _, valid = rig.project(pts)
    assert valid.all()
    assert ((pix[:, 0] - torch.tensor([320.0, 240.0], dtype=torch.float64)).abs() < 25).all()  # looks at the centre
    assert (pix[:, 2, 1] < pix[:, 1, 1]).all()  # z up runs up the image
    with pytest.raises(ValueError, match="views"):
        make_rig(0)
    with pytest.raises(ValueError, match="size"):
        make_rig(2, (0, 10))


def test_rays_reproject_onto_their_pixels():
    rig = make_rig(2, SIZE)
    rays = pixel_rays(rig)  # (V, H*W, 3)
    h, w = SIZE
    rows, cols = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    pts = rig.centers[:, None] + 3.0 * rays  # (V, H*W, 3) 3 m along each ray
    pix, _, _ = rig.project(pts.reshape(-1, 3))  # (V, V*H*W, 2)
    own = torch.stack([pix[v, v * h * w:(v + 1) * h * w] for v in range(2)])  # (V, H*W, 2)
    expected = torch.stack([cols, rows], -1).reshape(-1, 2).to(own)
    assert (own - expected).abs().max() < 0.01  # grid-interpolated undistortion, within 0.01 px


def test_hits_are_consistent_with_projection(cap):
    rig = cap.rig.to(dtype=torch.float32)
    joints, toes = cap.joints[:2].float(), cap.toes[:2].float()
    parts = body_parts(joints, toes, cap.subject, cap.motion.scale)
    hits = trace(parts, rig, pixel_rays(rig))
    world = rig.centers[hits.view] + hits.depth[:, None] * pixel_rays(rig)[hits.view, hits.pixel]  # (M, 3)
    pix, _, _ = rig.project(world)  # (V, M, 2)
    own = pix[hits.view, torch.arange(len(world))]  # (M, 2)
    w = rig.max_image_size[1]
    expected = torch.stack([hits.pixel % w, hits.pixel // w], -1).to(own)
    assert (own - expected).abs().max() < 0.05
    # Hits lie on their part's surface: the local point is at the rounded cone's radius (checked on the head).
    head = hits.part == PART_NAMES.index("head")
    assert ((hits.point[head].norm(dim=-1) - 1).abs() < 1e-3).all()


def test_trace_batched_matches_loop(cap):
    rig = cap.rig.to(dtype=torch.float32)
    rays = pixel_rays(rig)
    parts = body_parts(cap.joints[:3].float(), cap.toes[:3].float(), cap.subject, cap.motion.scale)
    batched = trace(parts, rig, rays)
    key = batched.frame * 10**7 + batched.view * 10**6 + batched.pixel
    order = key.argsort()
    for b in range(3):
        one = body_parts(cap.joints[b:b + 1].float(), cap.toes[b:b + 1].float(), cap.subject, cap.motion.scale)
        single = trace(one, rig, rays)
        mine = order[batched.frame[order] == b]
        k1 = single.view * 10**6 + single.pixel
        o1 = k1.argsort()
        assert torch.equal(key[mine] - b * 10**7, k1[o1])
        assert torch.equal(batched.part[mine], single.part[o1])
        torch.testing.assert_close(batched.depth[mine], single.depth[o1])


def test_culling_loses_no_pixel():
    # Naive reference: every pixel against every part, nearest hit wins (no boxes, no 2D culling).
    rig = make_rig(2, (36, 48), radius_m=3.5).to(dtype=torch.float32)
    walk = walk_circle(2, 25.0, sample_subject(7), seed=7)
    parts = body_parts(walk.joints.float(), walk.toes.float(), sample_subject(7), walk.scale)
    rays = pixel_rays(rig)  # (V, H*W, 3)
    hits = trace(parts, rig, rays)
    b, p = parts.length.shape
    v, hw = rays.shape[:2]
    labels = torch.full((b, v, hw), -1, dtype=torch.int64)
    labels[hits.frame, hits.view, hits.pixel] = hits.part
    inv = parts.rotation.transpose(-1, -2) / parts.scale[..., :, None]  # (B, P, 3, 3)
    o = torch.einsum("bpij,bvpj->bvpi", inv, rig.centers[None, :, None] - parts.origin[:, None])  # (B, V, P, 3)
    d = torch.einsum("bpij,vnj->bvpni", inv, rays)  # (B, V, P, HW, 3)
    stretch = d.norm(dim=-1)
    o = o[:, :, :, None].expand_as(d)
    size = lambda x: x[:, None, :, None].expand(b, v, p, hw).reshape(-1)  # noqa: E731
    t, _ = intersect_rounded_cones(o.reshape(-1, 3), (d / stretch[..., None]).reshape(-1, 3), size(parts.length),
                                   size(parts.radius[..., 0]), size(parts.radius[..., 1]))
    depth = (t.reshape(b, v, p, hw) / stretch)
    nearest = depth.min(2)
    ref = torch.where(torch.isfinite(nearest.values), nearest.indices, -1)  # (B, V, HW)
    assert (ref >= 0).sum() > 100
    assert torch.equal(labels, ref)


def _rounded_cone_sdf(p: torch.Tensor, length: float, r0: float, r1: float) -> torch.Tensor:
    """Signed distance to the rounded cone (iq's sdRoundCone), naive reference."""
    q = torch.stack([p[..., :2].norm(dim=-1), p[..., 2]], -1)
    b = (r0 - r1) / length
    a = math.sqrt(1 - b * b)
    k = q[..., 0] * (-b) + q[..., 1] * a
    d_mid = q[..., 0] * a + q[..., 1] * b - r0
    d0 = q.norm(dim=-1) - r0
    d1 = (q - torch.tensor([0.0, length], dtype=p.dtype)).norm(dim=-1) - r1
    return torch.where(k < 0, d0, torch.where(k > a * length, d1, d_mid))


@pytest.mark.parametrize("shape", [(0.4, 0.08, 0.05), (0.3, 0.05, 0.09), (1e-4, 0.1, 0.1)])
def test_intersection_matches_sdf_march(shape):
    length, r0, r1 = shape
    gen = torch.Generator().manual_seed(0)
    n = 300
    origin = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    origin = origin / origin.norm(dim=-1, keepdim=True) * 1.5 + torch.tensor([0.0, 0.0, length / 2])
    target = torch.rand(n, 3, generator=gen, dtype=torch.float64) * torch.tensor([0.24, 0.24, length + 0.2])
    target = target - torch.tensor([0.12, 0.12, 0.1])
    d = torch.nn.functional.normalize(target - origin, dim=-1)
    full = lambda x: torch.full((n,), x, dtype=torch.float64)  # noqa: E731
    t, normal = intersect_rounded_cones(origin, d, full(length), full(r0), full(r1))
    steps = torch.linspace(0, 3.0, 30001, dtype=torch.float64)  # 0.1 mm steps
    sdf = _rounded_cone_sdf(origin[:, None] + steps[None, :, None] * d[:, None], length, r0, r1)  # (n, S)
    inside = sdf < 0
    hit = inside.any(1)
    t_ref = torch.where(hit, steps[inside.float().argmax(1)], torch.full_like(steps[:n], float("inf")))
    assert hit.float().mean() > 0.3
    assert torch.equal(torch.isfinite(t), hit)
    assert (t[hit] - t_ref[hit]).abs().max() < 2e-4
    p = origin[hit] + t[hit, None] * d[hit]
    eps = 1e-6
    grad = torch.stack([(_rounded_cone_sdf(p + eps * e, length, r0, r1) - _rounded_cone_sdf(p - eps * e, length, r0,
                                                                                          r1)) / (2 * eps)
                        for e in torch.eye(3, dtype=torch.float64)], -1)
    torch.testing.assert_close(normal[hit], torch.nn.functional.normalize(grad, dim=-1), atol=1e-4, rtol=0)


def test_tracing_inputs_are_checked():
    with pytest.raises(ValueError, match="direction"):
        intersect_rounded_cones(torch.zeros(3, 3), torch.zeros(2, 3), torch.ones(3), torch.ones(3), torch.ones(3))
    with pytest.raises(ValueError, match="r1"):
        intersect_rounded_cones(torch.zeros(3, 3), torch.zeros(3, 3), torch.ones(3), torch.ones(3), torch.ones(2))
    rig = make_rig(1, (8, 8)).to(dtype=torch.float32)
    walk = walk_circle(1, 25.0, sample_subject(0))
    parts = body_parts(walk.joints.float(), walk.toes.float(), sample_subject(0), walk.scale)
    with pytest.raises(ValueError, match="rays"):
        trace(parts, rig, torch.zeros(1, 10, 3))


def test_walk_circle_properties():
    sub = sample_subject(3)
    walk = walk_circle(250, 25.0, sub, radius_m=1.5, speed_mps=1.1, seed=3)
    j = walk.joints
    assert j.shape == (250, len(body.JOINT_NAMES), 3) and walk.toes.shape == (250, 2, 3)
    # The stance foot touches the floor in every frame, neither foot goes below it.
    lows = torch.stack([torch.minimum(h[:, 2] - rh, t[:, 2] - rt) for h, t, rh, rt in
                        (foot_spheres(j[:, body.JOINT_NAMES.index(f"{s}_ankle")], walk.toes[:, k], walk.scale)
                         for k, s in enumerate(("left", "right")))])
    assert lows.amin(0).abs().max() < 1e-9
    pelvis = j[:, body.JOINT_NAMES.index("pelvis")]
    radius = pelvis[:, :2].norm(dim=-1)
    assert ((radius - 1.5).abs() < 0.15).all()
    step = (pelvis[1:, :2] - pelvis[:-1, :2]).norm(dim=-1) * 25  # m/s
    assert abs(step.mean().item() - 1.1) < 0.1
    # Heading along the tangent: the torso faces where the pelvis goes.
    forward = body.limb_poses(j).rotation[:, body.LIMB_NAMES.index("torso"), :, 0]  # (T, 3)
    vel = torch.nn.functional.normalize(pelvis[2:] - pelvis[:-2], dim=-1)
    assert ((forward[1:-1, :2] * vel[:, :2]).sum(-1) > 0.9).all()
    # Legs alternate; knees bend in swing.
    la, ra = j[:, body.JOINT_NAMES.index("left_ankle"), 2], j[:, body.JOINT_NAMES.index("right_ankle"), 2]
    assert torch.corrcoef(torch.stack([la, ra]))[0, 1] < 0
    assert (la.max() - la.min()) > 0.1
    periodic = walk_circle(250, 25.0, sub, variation=0.0, seed=3)
    varied = walk_circle(250, 25.0, sub, variation=1.0, seed=4)
    assert not torch.allclose(periodic.joints, varied.joints)
    with pytest.raises(ValueError, match="frames"):
        walk_circle(0, 25.0, sub)
    with pytest.raises(ValueError, match="speed_mps"):
        walk_circle(10, 25.0, sub, speed_mps=0.0)


def test_bad_arguments():
    with pytest.raises(ValueError, match="frames"):
        make_capture(frames=0, size=SIZE)
    with pytest.raises(TypeError, match="frames"):
        make_capture(frames=2.5, size=SIZE)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="views"):
        make_capture(frames=1, views=0, size=SIZE)
    with pytest.raises(ValueError, match="size"):
        make_capture(frames=1, size=(0, 10))
    with pytest.raises(ValueError, match="size"):
        make_capture(frames=1, size=(1, 2, 3))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="fps"):
        make_capture(frames=1, size=SIZE, fps=0)
    with pytest.raises(ValueError, match="background_frames"):
        make_capture(frames=1, size=SIZE, background_frames=-1)
    with pytest.raises(ValueError, match="noise_sigma"):
        make_capture(frames=1, size=SIZE, noise_sigma=-1.0)
    with pytest.raises(TypeError, match="motion"):
        make_capture(frames=1, size=SIZE, motion=3)  # type: ignore[arg-type]
    with pytest.raises(FileNotFoundError, match="BVH"):
        make_capture(frames=1, size=SIZE, motion="no/such/file.bvh")
    with pytest.raises(TypeError, match="rig"):
        make_capture(frames=1, rig="cams")  # type: ignore[arg-type]


def test_custom_rig_and_no_background():
    rig = make_rig(2, (60, 80), radius_m=4.0)
    cap = make_capture(frames=2, rig=rig, background_frames=0)
    assert cap.rig.sizes == ((60, 80), (60, 80)) and not cap.has_background
    assert cap.frames(1).shape == (1, 2, 3, 60, 80)


def test_renders_on_device(device):
    cap = make_capture(frames=2, views=2, size=(60, 80), seed=0, background_frames=1, device=device)
    frames = cap.frames([0, 1])
    assert frames.device.type == device.type and cap.joints.device.type == device.type
    ref = make_capture(frames=2, views=2, size=(60, 80), seed=0, background_frames=1)
    agree = (cap.true_masks([0, 1]).cpu() == ref.true_masks([0, 1])).float().mean()
    assert agree > 0.999
    assert (frames.cpu().int() - ref.frames([0, 1]).int()).abs().float().mean() < 0.5


def test_cli_synth_writes_a_capture_folder(tmp_path):
    import cv2

    from limbtorch.cli import main

    out = tmp_path / "cap"
    preview = tmp_path / "preview.png"
    code = main(["synth", str(out), "--frames", "3", "--views", "2", "--size", "60", "80", "--seed", "4",
                 "--background-frames", "2", "--preview", str(preview), "--quiet"])
    assert code == 0
    assert (out / "calibration.json").is_file() and (out / "joints.npz").is_file()
    assert len(list((out / "frames" / "cam0").glob("*.png"))) == 3
    opened = Capture.open(out)
    cap = make_capture(frames=3, views=2, size=(60, 80), seed=4, background_frames=2)
    assert torch.equal(opened.joints.to(cap.joints), cap.joints)  # identical ground truth
    assert torch.equal(opened.frames([0, 1, 2]), cap.frames([0, 1, 2]))  # lossless
    image = cv2.imread(str(preview))
    assert image.shape == (60, 160, 3)  # two views side by side
    assert main(["synth", str(out), "--frames", "0", "--quiet", "--overwrite"]) == 1  # ValueError -> exit 1


def test_synth_command_refuses_bad_arguments_before_rendering(tmp_path, capsys):
    # Found in review: --drift nan wrote black frames, a .txt preview ended in a cv2 traceback.
    from limbtorch.cli import main

    for argv in (["--drift", "nan"], ["--preview", str(tmp_path / "p.txt")]):
        assert main(["synth", str(tmp_path / "cap"), "--frames", "2", "--size", "24", "32", *argv]) == 1
        assert "error" in capsys.readouterr().err
    assert not (tmp_path / "cap").exists()


def test_make_capture_refuses_non_finite_settings():
    # Found in review: drift NaN gave black frames, fps inf one pose, seed 1.5 the capture of seed 1.
    from limbtorch.synthetic import make_capture

    for kwargs, error in (({"illumination_drift": float("nan")}, ValueError), ({"fps": float("inf")}, ValueError),
                          ({"fps": True}, ValueError), ({"noise_sigma": float("inf")}, ValueError),
                          ({"seed": 1.5}, TypeError)):
        with pytest.raises(error, match=next(iter(kwargs))):
            make_capture(frames=2, views=2, size=(24, 32), background_frames=0, **kwargs)
