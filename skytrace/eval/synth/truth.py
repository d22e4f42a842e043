"""Ground truth of a rendered clip: per-frame position, velocity and box, saved beside the video,
and the same in MMAUD's challenge layout.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skytrace.io.files import atomic_path, write_table
from skytrace.labelling import drones
from skytrace.types import Intrinsics


@dataclass
class GroundTruth:
    frame: np.ndarray
    t_s: np.ndarray
    position_cam_m: np.ndarray  # (T, 3)
    velocity_cam_mps: np.ndarray
    position_world_m: np.ndarray
    box_xyxy_px: np.ndarray  # (T, 4), NaN where not visible
    visible: np.ndarray
    yaw_rad: np.ndarray
    drone: str
    intrinsics: Intrinsics
    camera_pitch_deg: float
    world_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    camera_deg: np.ndarray | None = None  # (T, 3) yaw, pitch offset, roll of a moving camera

    @property
    def camera_static(self) -> bool:
        return self.camera_deg is None or not np.any(self.camera_deg)

    def save(self, path: Path) -> None:
        """CSV of per-frame truth plus a JSON sidecar with camera and type."""
        cols = {
            "frame": self.frame,
            "time_s": self.t_s,
            "X": self.position_cam_m[:, 0],
            "Y": self.position_cam_m[:, 1],
            "Z": self.position_cam_m[:, 2],
            "VX": self.velocity_cam_mps[:, 0],
            "VY": self.velocity_cam_mps[:, 1],
            "VZ": self.velocity_cam_mps[:, 2],
            "world_x": self.position_world_m[:, 0],
            "world_y": self.position_world_m[:, 1],
            "world_z": self.position_world_m[:, 2],
            "x_min": self.box_xyxy_px[:, 0],
            "y_min": self.box_xyxy_px[:, 1],
            "x_max": self.box_xyxy_px[:, 2],
            "y_max": self.box_xyxy_px[:, 3],
            "visible": self.visible.astype(np.int8),
            "yaw_rad": self.yaw_rad,
        }
        if self.camera_deg is not None:
            for j, name in enumerate(
                ("camera_yaw_deg", "camera_pitch_offset_deg", "camera_roll_deg")
            ):
                cols[name] = self.camera_deg[:, j]
        write_table(cols, sidecar(path, ".csv"), None)
        meta = {
            "drone": self.drone,
            "intrinsics": self.intrinsics.to_dict(),
            "camera_pitch_deg": self.camera_pitch_deg,
            "world_from_camera": self.world_from_camera.tolist(),
        }
        with atomic_path(sidecar(path, ".json")) as tmp:
            tmp.write_text(json.dumps(meta, indent=2))


def save_mmaud(
    truth: GroundTruth, folder: Path, *, t0_s: float = 1.7e9, rate_hz: float = 10.0
) -> None:
    """The truth in MMAUD's challenge layout, as a Leica total station would have recorded it.

    ``ground_truth/<t>.npy`` (world XYZ, metres) and ``class/<t>.npy`` at ``rate_hz``,
    ``extrinsics.json`` (``T_leica_camera``, the camera at the first frame), ``leica.csv``
    (the same positions as a V1 rosbag export) and ``frames.csv`` (each video frame's
    absolute timestamp), so the MMAUD loader reads rendered sequences like real ones.
    """
    from skytrace.eval.mmaud import TruthTrack, write_challenge, write_leica_csv

    step = (
        max(int(round(1.0 / (rate_hz * (truth.t_s[1] - truth.t_s[0])))), 1)
        if len(truth.t_s) > 1
        else 1
    )
    idx = np.arange(0, len(truth.t_s), step)
    class_id = drones.MMAUD_TYPES.index(truth.drone) if truth.drone in drones.MMAUD_TYPES else -1
    track = TruthTrack(
        t0_s + truth.t_s[idx], truth.position_world_m[idx], "leica", np.full(len(idx), class_id)
    )
    write_challenge(folder, track)
    write_leica_csv(folder / "leica.csv", track)
    (folder / "extrinsics.json").write_text(
        json.dumps({"T_leica_camera": truth.world_from_camera.tolist()})
    )
    write_table({"frame": truth.frame, "t_s": t0_s + truth.t_s}, folder / "frames.csv", None)


def sidecar(base: Path, ext: str) -> Path:
    """``clip.truth`` + ``.csv`` → ``clip.truth.csv`` (``with_suffix`` would drop ``.truth``)."""
    return base.with_name(base.name + ext)


def truth_path(video: Path) -> Path:
    return video.with_name(video.stem + ".truth")


def load_truth(video: str | Path) -> GroundTruth:
    import pyarrow.csv as pacsv

    base = truth_path(Path(video))
    table = pacsv.read_csv(sidecar(base, ".csv"))
    col = {name: table[name].to_numpy(zero_copy_only=False) for name in table.column_names}
    meta = json.loads(sidecar(base, ".json").read_text())
    ki = meta["intrinsics"]
    k = Intrinsics(ki["fx"], ki["fy"], ki["cx"], ki["cy"], ki["width_px"], ki["height_px"], "given")
    f = lambda *names: np.column_stack([np.asarray(col[n], float) for n in names])  # noqa: E731
    return GroundTruth(
        col["frame"].astype(int),
        col["time_s"].astype(float),
        f("X", "Y", "Z"),
        f("VX", "VY", "VZ"),
        f("world_x", "world_y", "world_z"),
        f("x_min", "y_min", "x_max", "y_max"),
        col["visible"].astype(bool),
        col["yaw_rad"].astype(float),
        meta["drone"],
        k,
        meta["camera_pitch_deg"],
        np.asarray(meta["world_from_camera"]),
        f("camera_yaw_deg", "camera_pitch_offset_deg", "camera_roll_deg")
        if "camera_yaw_deg" in col
        else None,
    )


def truth_for_clip(truth: GroundTruth, start_s: float, frames: int) -> np.ndarray:
    """Camera-frame truth (frames, 3) of a clip cut from ``start_s`` of the rendered video."""
    first = int(np.searchsorted(truth.t_s, start_s - 1e-6))
    out = np.full((frames, 3), np.nan)
    part = truth.position_cam_m[first : first + frames]
    out[: len(part)] = part
    return out
