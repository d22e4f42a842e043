"""MMAUD ground truth: read both published forms, associate in time, compare in one frame.

MMAUD (Yuan et al., 2024) measures the drone with a Leica Nova MS60 total
station at about 5-10 Hz while the RGB camera runs at 30 Hz. Two forms:

- **V1 rosbags**, whose Leica topic a user exports to CSV (``rostopic echo -p``
  writes ``%time, field.header.stamp, field.point.x, …``; any CSV with a time
  column and x, y, z columns is read): :func:`read_leica_csv`.
- **Challenge folders** (UG2+): one sequence per folder, ``ground_truth/<t>.npy``
  holding the drone's XYZ in the Leica frame (the file name is the timestamp in
  seconds) and, in V2/V3, ``class/<t>.npy`` with a class id: :func:`read_challenge`.

Two ways to compare an estimate (camera frame) with this truth (Leica frame):
with the RGB–Leica extrinsics, ``T_leica_camera``, as the paper scores
(:func:`camera_to_world`), or, when they are unknown, after a least-squares
similarity alignment (Umeyama 1991, as the evo package does): :func:`umeyama`.
Times are associated by linear interpolation between truth samples, never
across a gap longer than ``max_gap_s`` (:func:`associate`).
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from skytrace.types import SkytraceError


class MmaudError(SkytraceError):
    """MMAUD files that cannot be read."""


@dataclass(frozen=True)
class TruthTrack:
    """Drone positions over time: ``t_s`` (N,) seconds (absolute stamps), ``xyz_m`` (N, 3) in ``frame``."""

    t_s: np.ndarray
    xyz_m: np.ndarray
    frame: str = "leica"
    class_id: np.ndarray | None = None  # (N,) int, where the source has one

    def __post_init__(self) -> None:
        if self.xyz_m.shape != (len(self.t_s), 3):
            raise MmaudError(
                f"truth positions have shape {self.xyz_m.shape}, expected ({len(self.t_s)}, 3)"
            )
        if len(self.t_s) > 1 and np.any(np.diff(self.t_s) <= 0):
            raise MmaudError("truth timestamps are not strictly increasing")


_TIME_COLUMNS = ("%time", "time", "timestamp", "t", "stamp", "field.header.stamp", "t_s")
_XYZ_COLUMNS = (
    ("x", "y", "z"),
    ("field.point.x", "field.point.y", "field.point.z"),
    ("field.pose.position.x", "field.pose.position.y", "field.pose.position.z"),
    ("field.position.x", "field.position.y", "field.position.z"),
)


def read_leica_csv(path: str | Path) -> TruthTrack:
    """Leica positions exported from a V1 rosbag (or any CSV with a time and x, y, z columns).

    Times in nanoseconds (rostopic's ``%time``) are converted to seconds.
    """
    p = Path(path)
    try:
        with p.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise MmaudError(f"{p}: cannot read ({exc.strerror})") from None
    if not rows:
        raise MmaudError(f"{p}: no rows")
    cols = {c.strip().lower(): c for c in rows[0]}
    tcol = next((cols[c] for c in _TIME_COLUMNS if c in cols), None)
    xyz = next(
        (tuple(cols[c] for c in names) for names in _XYZ_COLUMNS if all(c in cols for c in names)),
        None,
    )
    if tcol is None or xyz is None:
        raise MmaudError(
            f"{p}: need a time column ({', '.join(_TIME_COLUMNS)}) and x, y, z columns; "
            f"found {', '.join(rows[0])}"
        )
    t = np.array([float(r[tcol]) for r in rows])
    if np.median(t) > 1e15:  # ROS nanoseconds
        t = t * 1e-9
    pts = np.array([[float(r[c]) for c in xyz] for r in rows])
    order = np.argsort(t, kind="stable")
    t, pts = t[order], pts[order]
    keep = np.concatenate([[True], np.diff(t) > 0])  # duplicate stamps: keep the first
    return TruthTrack(t[keep], pts[keep])


def write_leica_csv(path: str | Path, track: TruthTrack) -> None:
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["%time", "field.point.x", "field.point.y", "field.point.z"])
        for t, (x, y, z) in zip(track.t_s, track.xyz_m, strict=True):
            w.writerow([f"{int(round(t * 1e9))}", repr(float(x)), repr(float(y)), repr(float(z))])


def read_challenge(folder: str | Path) -> TruthTrack:
    """A challenge sequence folder: ``ground_truth/<t>.npy`` (XYZ) and optional ``class/<t>.npy``."""
    root = Path(folder)
    gt_dir = root / "ground_truth"
    files = sorted(gt_dir.glob("*.npy"), key=lambda p: float(p.stem)) if gt_dir.is_dir() else []
    if not files:
        raise MmaudError(f"{root}: no ground_truth/<timestamp>.npy files")
    t, pts = [], []
    for f in files:
        a = np.asarray(np.load(f), dtype=np.float64).reshape(-1)
        if a.size < 3:
            raise MmaudError(f"{f}: expected at least 3 numbers (x, y, z), found {a.size}")
        t.append(float(f.stem))
        pts.append(a[:3])
    classes = None
    cls_dir = root / "class"
    if cls_dir.is_dir():
        by_t = {
            float(p.stem): int(np.asarray(np.load(p)).reshape(-1)[0]) for p in cls_dir.glob("*.npy")
        }
        classes = np.array([by_t.get(x, -1) for x in t])
    return TruthTrack(np.array(t), np.array(pts), "leica", classes)


def write_challenge(folder: str | Path, track: TruthTrack) -> None:
    root = Path(folder)
    (root / "ground_truth").mkdir(parents=True, exist_ok=True)
    for i, t in enumerate(track.t_s):
        np.save(root / "ground_truth" / f"{t:.6f}.npy", track.xyz_m[i].astype(np.float64))
    if track.class_id is not None:
        (root / "class").mkdir(exist_ok=True)
        for t, c in zip(track.t_s, track.class_id, strict=True):
            np.save(root / "class" / f"{t:.6f}.npy", np.array([int(c)]))


def read_extrinsics(path: str | Path) -> np.ndarray:
    """``T_leica_camera`` (4, 4): a .npy, a text file of 16 numbers, or JSON with a 4x4 under any key."""
    p = Path(path)
    try:
        if p.suffix == ".npy":
            m = np.load(p)
        elif p.suffix == ".json":
            obj = json.loads(p.read_text())
            m = (
                obj
                if isinstance(obj, list)
                else next(v for v in obj.values() if isinstance(v, list))
            )
        else:
            m = np.array(p.read_text().replace(",", " ").split(), float)
        m = np.asarray(m, float).reshape(4, 4)
    except (OSError, ValueError, StopIteration) as exc:
        raise MmaudError(f"{p}: not a 4x4 transform ({exc})") from None
    if not np.allclose(m[3], [0, 0, 0, 1]) or abs(np.linalg.det(m[:3, :3]) - 1) > 1e-3:
        raise MmaudError(
            f"{p}: not a rigid transform (bottom row {m[3].tolist()}, det R {np.linalg.det(m[:3, :3]):.4f})"
        )
    return m


def associate(t_query_s: np.ndarray, track: TruthTrack, max_gap_s: float = 0.25) -> np.ndarray:
    """Truth positions (M, 3) at ``t_query_s`` by linear interpolation; NaN outside or across gaps."""
    tq = np.asarray(t_query_s, float)
    t, n = track.t_s, len(track.t_s)
    out = np.full((len(tq), 3), np.nan)
    if n == 0:
        return out
    left = np.searchsorted(t, tq, side="right") - 1  # t[left] <= tq
    right = left + 1
    valid = left >= 0
    lc, rc = np.clip(left, 0, n - 1), np.clip(right, 0, n - 1)
    on_sample = valid & np.isclose(tq, t[lc], rtol=0, atol=1e-9)
    between = valid & (right < n) & ~on_sample & (t[rc] - t[lc] <= max_gap_s)
    w = ((tq - t[lc]) / np.maximum(t[rc] - t[lc], 1e-12))[:, None]
    out[between] = (track.xyz_m[lc] * (1 - w) + track.xyz_m[rc] * w)[between]
    out[on_sample] = track.xyz_m[lc[on_sample]]
    return out


def camera_to_world(points_cam_m: np.ndarray, t_world_camera: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points into the world (Leica) frame with a 4x4 ``T_world_camera``."""
    p = np.asarray(points_cam_m, float)
    return p @ t_world_camera[:3, :3].T + t_world_camera[:3, 3]


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = True
) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising Σ‖dst − (s R src + t)‖² (Umeyama 1991); rows with NaN are left out."""
    ok = np.all(np.isfinite(src), axis=1) & np.all(np.isfinite(dst), axis=1)
    x, y = np.asarray(src, float)[ok], np.asarray(dst, float)[ok]
    if len(x) < 3:
        raise MmaudError(f"alignment needs at least 3 matched positions, got {len(x)}")
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    cov = yc.T @ xc / len(x)
    u, d, vt = np.linalg.svd(cov)
    s_fix = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s_fix[2, 2] = -1
    r = u @ s_fix @ vt
    var = (xc**2).sum() / len(x)
    s = float(np.trace(np.diag(d) @ s_fix) / var) if with_scale else 1.0
    t = my - s * r @ mx
    return s, r, t


def align(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> np.ndarray:
    """``src`` mapped onto ``dst`` by the best similarity (or rigid) transform."""
    s, r, t = umeyama(src, dst, with_scale)
    return s * np.asarray(src, float) @ r.T + t
