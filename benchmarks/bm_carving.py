"""Carving, CPU: the ray sampler (``sample_candidates``: 20,000 rays x 40 steps x 4 views in one 2 m box, rays
looked up in a precomputed ``ray_table``; and the same with back-projection of the drawn pixels), the hull
sampler, the dense visual hull of a 2 m cube at 2 cm (1 M voxels x 4 views; coarse-to-fine, against the
voxel-by-voxel pass), its reprojection, and the slab ray-box test (1 M rays). Masks: the exact person masks of
frame 0 of the built-in capture (4 views at 640 x 480); the box: 2 m around the person, floor to 2 m.
"""

from __future__ import annotations

import torch

from benchmarks.harness import Case, Metric
from limbtorch import body
from limbtorch.cameras import CameraRig
from limbtorch.carving import ray_box_intersect, ray_table, sample_candidates, visual_hull
from limbtorch.viz import reproject_hull

__all__ = ["cases", "scene"]

_GROUP = "carving"


def scene(size: tuple[int, int] = (480, 640)) -> tuple[CameraRig, torch.Tensor, torch.Tensor]:
    """The carving benchmark's scene: the built-in capture's float32 rig (4 views), frame 0's exact masks
    (1, V, H, W) and a (2, 3) box 2 m on a side around the person, from the floor up."""
    from limbtorch.synthetic import make_capture

    cap = make_capture(frames=1, views=4, size=size, seed=0, background_frames=0)
    pelvis = cap.joints[0, body.JOINT_NAMES.index("pelvis")].float()
    box = torch.stack([torch.cat([pelvis[:2] - 1.0, pelvis.new_zeros(1)]), torch.cat([pelvis[:2] + 1.0,
                                                                                        pelvis.new_full((1,), 2.0)])])
    return cap.rig.to(dtype=torch.float32), cap.true_masks([0]), box


def cases(quick: bool) -> list[Case | Metric]:
    size = (120, 160) if quick else (480, 640)
    rig, masks, box = scene(size)
    table = ray_table(rig)
    n_rays, n_steps, step = (2000 if quick else 20000), 40, 0.05
    params = {"views": rig.num_views, "size": list(size), "rays": n_rays, "steps": n_steps, "step_m": step}

    def rays(with_table: bool) -> object:
        return sample_candidates(masks, rig, box[None], n_rays, step, torch.Generator().manual_seed(0),
                                 max_steps=n_steps, rays=table if with_table else None)

    voxel = 0.05 if quick else 0.02
    hull = visual_hull(masks, rig, box, voxel)
    hull_params = {"views": rig.num_views, "size": list(size), "box_m": 2.0, "voxel_m": voxel,
                   "voxels": int(hull.occupied[0].numel())}
    g = torch.Generator().manual_seed(0)
    origins = torch.rand(1_000_000, 3, generator=g) * 4 - 2
    dirs = torch.nn.functional.normalize(torch.randn(1_000_000, 3, generator=g), dim=-1)

    def summary() -> dict[str, float | str]:
        cand = rays(True)
        return {"valid_candidates": int(cand.valid.sum()), "candidates": int(cand.valid.numel()),
                "occupied_voxels": int(hull.occupied.sum())}

    return [
        Case(_GROUP, "sample_candidates_rays", lambda: rays(True), {**params, "ray_table": True},
             items=n_rays * n_steps),
        Case(_GROUP, "sample_candidates_rays_backproject", lambda: rays(False), {**params, "ray_table": False},
             reference="sample_candidates_rays", items=n_rays * n_steps),
        Case(_GROUP, "sample_candidates_hull", lambda: sample_candidates(
            masks, rig, box[None], n_rays, step, torch.Generator().manual_seed(0), max_steps=n_steps,
            sampler="hull"), {**params, "sampler": "hull", "voxel_m": step}, reference="sample_candidates_rays"),
        Case(_GROUP, "visual_hull_dense", lambda: visual_hull(masks, rig, box, voxel, coarse=1),
             {**hull_params, "coarse": 1}, items=hull_params["voxels"]),
        Case(_GROUP, "visual_hull", lambda: visual_hull(masks, rig, box, voxel), {**hull_params, "coarse": 8},
             reference="visual_hull_dense", items=hull_params["voxels"]),
        Case(_GROUP, "reproject_hull", lambda: reproject_hull(hull, rig), hull_params),
        Case(_GROUP, "ray_box_intersect", lambda: ray_box_intersect(origins, dirs, box), {"rays": 1_000_000},
             items=1_000_000),
        Metric(_GROUP, "counts", summary, params),
    ]
