from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

HALMSTAD = Path(__file__).resolve().parents[2] / "shared" / "data" / "halmstad"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def mavic_clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A rendered 1280x720, 30 fps, 10 s clip of a DJI Mavic 3 at 8-40 m, with truth."""
    from skytrace.eval.synth import SceneConfig, render

    path = tmp_path_factory.mktemp("render") / "mavic3.mp4"
    render(path, SceneConfig(drone="dji-mavic-3", duration_s=10.0, min_range_m=8.0,
                             max_range_m=40.0, seed=1))
    return path


def write_video(path: Path, frames: list[np.ndarray], fps: float = 30.0, rotation_deg: int = 0) -> Path:
    from skytrace.io.files import VideoWriter

    h, w = frames[0].shape[:2]
    with VideoWriter(path, w, h, fps, rotation_deg=rotation_deg) as writer:
        for f in frames:
            writer.write(f)
    return path
