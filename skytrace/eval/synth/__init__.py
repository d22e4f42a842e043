"""Synthetic ground-to-sky drone clips with exact ground truth (the renderer).

One module per job: :mod:`.scene` (config, camera, trajectory), :mod:`.mesh`, :mod:`.sky`
(sky, drone drawing, distractors), :mod:`.truth` (ground truth, MMAUD export) and
:mod:`.renderer` (the frame loop).

A drone mesh built from the catalog's dimensions (body, arms, motors,
semi-transparent rotor discs, landing gear where the type has one) flies a
smooth path through random waypoints in front of a sky with a gradient and
drifting clouds, seen by a static pinhole camera tilted up by ``pitch_deg``.
Frames are rendered with 4x supersampling around the drone, get sensor noise
and are encoded to H.264.

Frames: world is metres, x east, y north, z up; the camera sits at the
origin looking north, tilted up. Camera frame: x right, y down, z forward.
Ground truth per frame: position and velocity in both frames, the tight
pixel box of the rendered drone (coverage ≥ 10 %), and visibility.
"""

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the same names, eagerly, for type checkers
    from skytrace.eval.synth.mesh import drone_mesh
    from skytrace.eval.synth.renderer import render
    from skytrace.eval.synth.scene import SceneConfig, camera_path, camera_rotation
    from skytrace.eval.synth.truth import GroundTruth, load_truth, save_mmaud, sidecar, truth_path

# Names load on first use (PEP 562), so ``SceneConfig`` (the CLI's help texts) costs no OpenCV.
_HOMES = {
    "GroundTruth": "truth",
    "SceneConfig": "scene",
    "camera_path": "scene",
    "camera_rotation": "scene",
    "drone_mesh": "mesh",
    "load_truth": "truth",
    "render": "renderer",
    "save_mmaud": "truth",
    "sidecar": "truth",
    "truth_path": "truth",
}

__all__ = [
    "GroundTruth",
    "SceneConfig",
    "camera_path",
    "camera_rotation",
    "drone_mesh",
    "load_truth",
    "render",
    "save_mmaud",
    "sidecar",
    "truth_path",
]


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_HOMES[name]}"), name)
