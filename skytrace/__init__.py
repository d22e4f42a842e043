"""skytrace: 3D drone trajectories and drone-type labels from ordinary videos.

``import skytrace`` defines names only: no heavy backends are imported here.
"""

from skytrace.types import (
    ClipLabel,
    Detections,
    FusedBox,
    Intrinsics,
    SkytraceError,
    Track2D,
    Track3D,
)

__version__ = "0.1.0"

__all__ = [
    "ClipLabel",
    "Detections",
    "FusedBox",
    "Intrinsics",
    "SkytraceError",
    "Track2D",
    "Track3D",
    "__version__",
]
