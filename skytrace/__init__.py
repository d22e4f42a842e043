"""skytrace: 3D drone trajectories and drone-type labels from ordinary videos.

``import skytrace`` defines names only: no heavy backends are imported here.

    result = skytrace.label("clip.mp4", drone_class="dji-mavic-3")
    result.to_pandas()            # one row per frame: box (px), X, Y, Z (m), sigmas
    result.write("out/")          # trajectory.csv, trajectory.parquet, label.json
    skytrace.acquire("dataset/", folders=["videos/"], label=True)
    skytrace.label_dataset("dataset/", executor="process", workers=8)
    ds = skytrace.open_dataset("dataset/")   # ds.clips, ds.frames: pyarrow tables
"""

from skytrace.api import acquire, label, label_dataset, label_frames, open_dataset
from skytrace.types import (
    ClipLabel,
    Detections,
    FusedBox,
    Intrinsics,
    LabelResult,
    SkytraceError,
    Track2D,
    Track3D,
)

__version__ = "0.1.0"

__all__ = [
    "ClipLabel",
    "acquire",
    "label",
    "label_dataset",
    "label_frames",
    "open_dataset",
    "Detections",
    "FusedBox",
    "Intrinsics",
    "LabelResult",
    "SkytraceError",
    "Track2D",
    "Track3D",
    "__version__",
]
