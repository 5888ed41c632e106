"""Space carving: silhouette-consistent 3D candidates from calibrated silhouettes.

``box``: ray-box intersection. ``table``: per-pixel ray tables (the caller holds one). ``rays``: the paper's
ray-search sampler. ``hull``: the dense visual hull and the hull sampler. ``voxels``: per-grid voxel tables (the
visual hull of a fixed grid as a lookup; the caller holds one). ``sample``: ``sample_candidates``, the entry point of
both samplers, and fixed-size random subsets (``pick_valid``, ``pick_compact``). ``occlusion``: the
views in which a point is hidden behind the person's hull. ``frame_keys``: per-frame keys of the samplers'
counter-based draws (a frame's candidates then do not depend on its batch).

A point is *silhouette-consistent* when it projects onto a foreground pixel in every view: in front of the
camera, inside the distortion's monotonic radius and inside that camera's own image (``CameraRig.project``'s
validity), rounded to the nearest pixel (``floor(u + 0.5)``, pixel centres at integers).
"""

from limbtorch._random import frame_keys
from limbtorch.carving.box import ray_box_intersect
from limbtorch.carving.hull import Hull, lattice_box, visual_hull
from limbtorch.carving.occlusion import hidden_views
from limbtorch.carving.sample import Candidates, foreground_views, pick_compact, pick_valid, sample_candidates
from limbtorch.carving.table import RayTable, ray_table
from limbtorch.carving.voxels import VoxelTable, table_bytes, voxel_table

__all__ = ["Candidates", "Hull", "RayTable", "VoxelTable", "foreground_views", "frame_keys", "hidden_views",
           "lattice_box", "pick_compact", "pick_valid", "ray_box_intersect", "ray_table", "sample_candidates",
           "table_bytes", "visual_hull", "voxel_table"]
