"""limbtorch: 3D human limb detection from calibrated multi-view video.

Silhouettes from per-pixel background mixtures, a silhouette-consistent 3D search inside each limb's learned
box, multi-view eigen models scoring each candidate by a likelihood ratio, and the pose of the nearest training
example (Bhatia, Sigal, Isard & Black 2004). ``Detector(...).propose(frames)`` returns scored 3D proposals per
limb and frame.
"""

from limbtorch import body, io, runner, synthetic, tracking
from limbtorch._version import __version__
from limbtorch.cameras import CameraRig
from limbtorch.capture import Capture
from limbtorch.detector import Detector
from limbtorch.eigen import EigenModel
from limbtorch.io import read_calibration, write_calibration
from limbtorch.models import DetectorConfig
from limbtorch.proposals import Proposals
from limbtorch.silhouette import BackgroundModel

__all__ = [
    "BackgroundModel",
    "CameraRig",
    "Capture",
    "Detector",
    "DetectorConfig",
    "EigenModel",
    "Proposals",
    "__version__",
    "body",
    "io",
    "read_calibration",
    "runner",
    "synthetic",
    "tracking",
    "write_calibration",
]
