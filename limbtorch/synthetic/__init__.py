"""The built-in synthetic capture: a textured articulated person walking, seen by calibrated cameras, with exact
ground truth (joints, per-view foreground masks and part labels).

``make_capture(frames, views, size, seed, motion="circle" | "walk.bvh")`` is the entry point.
"""

from __future__ import annotations

from limbtorch.synthetic.capture import SyntheticCapture, SyntheticFrames, make_capture
from limbtorch.synthetic.motion import Motion, walk_circle
from limbtorch.synthetic.scene import make_rig
from limbtorch.synthetic.subject import PART_NAMES, Subject, sample_subject

__all__ = ["PART_NAMES", "Motion", "Subject", "SyntheticCapture", "SyntheticFrames", "make_capture", "make_rig",
           "sample_subject", "walk_circle"]
