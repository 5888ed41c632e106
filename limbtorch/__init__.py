"""limbtorch: 3D human limb detection from calibrated multi-view video."""

from limbtorch.cameras import CameraRig

__version__ = "0.1.0"
__all__ = ["CameraRig", "__version__"]
