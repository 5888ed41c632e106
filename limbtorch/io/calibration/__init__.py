"""Calibration files: limbtorch JSON (read/write), the anipose/Pose2Sim camera TOML (read/write), OpenCV
FileStorage XML/YAML, EasyMocap (read/write), CMU Panoptic JSON, Qualisys .qca.txt, Middlebury.

Every reader returns a float64 :class:`~limbtorch.cameras.CameraRig` with translations in metres. Files whose
contents are wrong raise ``ValueError`` naming the file and the field (missing key, wrong matrix size, NaN/inf,
a rotation that is not one, a non-positive focal length, unknown units).
"""

from limbtorch.io.calibration._common import UNITS
from limbtorch.io.calibration.camera_toml import read_camera_toml, write_camera_toml
from limbtorch.io.calibration.easymocap import read_easymocap, write_easymocap
from limbtorch.io.calibration.limbtorch_json import read_limbtorch_json, write_calibration
from limbtorch.io.calibration.middlebury import read_middlebury_par
from limbtorch.io.calibration.opencv import read_filestorage, read_opencv_cameras
from limbtorch.io.calibration.panoptic import read_panoptic_json
from limbtorch.io.calibration.qualisys import read_qualisys_qca
from limbtorch.io.calibration.read import read_calibration

__all__ = ["UNITS", "read_calibration", "read_camera_toml", "read_easymocap", "read_filestorage", "read_limbtorch_json",
           "read_middlebury_par", "read_opencv_cameras", "read_panoptic_json", "read_qualisys_qca", "write_calibration",
           "write_camera_toml", "write_easymocap"]
