"""Figures of the studies, the benchmarks and the labels (matplotlib; PNG, and SVG too for trajectories).

Each function draws one figure from numbers already computed elsewhere and writes it to
``path``; none computes a label or a metric. matplotlib is imported on first use, with
the non-interactive Agg backend.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["svg.fonttype"] = "none"  # SVG text stays text: searchable, editable

    return plt


def bar_chart(rows: dict[str, dict[str, Any]], path: Path, title: str, key: str) -> None:
    """Horizontal bars of ``rows[name][key]`` (metres) per row name."""
    plt = _pyplot()
    names = list(rows)
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(names) + 1.2))
    ax.barh(names, [rows[n][key] for n in names], color="#4c72b0")
    for i, n in enumerate(names):
        ax.text(rows[n][key], i, f" {rows[n][key]:.2f}", va="center", fontsize=8)
    ax.invert_yaxis()
    ax.set_title(title)
    ax.set_xlabel(
        {"e3d_mean_m": "mean 3D error (m)", "D_z_m": "mean |Z error|, D_z (m)"}.get(key, key)
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def sensitivity_heatmap(e: np.ndarray, grid: np.ndarray, path: Path) -> None:
    """Mean 3D error (m) over the γ_Q,z (rows) × γ_R,h (columns) grid, one value per cell."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 4.2))
    im = ax.imshow(e, origin="lower", cmap="viridis")
    ax.set_xticks(range(len(grid)), [f"{g:g}" for g in grid])
    ax.set_yticks(range(len(grid)), [f"{g:g}" for g in grid])
    ax.set_xlabel("γ_R,h (box-size measurement noise scale)")
    ax.set_ylabel("γ_Q,z (depth process noise scale)")
    for i in range(len(grid)):
        for j in range(len(grid)):
            ax.text(j, i, f"{e[i, j]:.2f}", ha="center", va="center", color="w", fontsize=8)
    fig.colorbar(im, label="mean 3D error (m)")
    ax.set_title("Sensitivity, paper model (h) + EKF")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def distance_curves(
    by_z: dict[str, list[float]], by_h: dict[str, list[float]], sigma_h: float, path: Path
) -> None:
    """Depth error (m) against true range and true box height, with the one-frame CRB."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, res, label in (
        (axes[0], by_z, "true range Z (m)"),
        (axes[1], by_h, "true box height (px)"),
    ):
        ax.plot(res["centre"], res["raw_cue"], "o-", label="raw cue f·H/h")
        ax.plot(res["centre"], res["refined"], "s-", label="refined (box model + RTS), all frames")
        ax.plot(
            res["centre"],
            res["refined_on_drone"],
            "^-",
            label="refined, frames whose box is on the drone",
        )
        ax.plot(res["centre"], res["crb"], "k--", label=f"one-frame CRB (σ_h = {sigma_h:.1f} px)")
        ax.set_xlabel(label)
        ax.set_ylabel("mean |Z error| (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[1].set_xscale("log")
    fig.suptitle("Depth error against distance and box size")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def extent_spread(data: dict[str, dict[str, dict[str, float]]], path: Path) -> None:
    """Per box source (an expert, the fused boxes, the box model), the median log ratio of
    its box's width and height to the true box's, with the 10th-90th percentile range,
    per difficulty (``data[name][difficulty]``, as ``studies.summarise_log_ratios``)."""
    plt = _pyplot()
    names = list(data)
    sets = [d for d in ("easy", "medium", "hard", "all") if any(d in data[n] for n in names)]
    colours = dict(
        zip(
            ("easy", "medium", "hard", "all"),
            ("#55a868", "#dd8452", "#c44e52", "#4c72b0"),
            strict=True,
        )
    )
    fig, axes = plt.subplots(1, 2, figsize=(11, 0.55 * len(names) + 1.6), sharey=True)
    step = 0.8 / max(len(sets), 1)
    for ax, side, title in ((axes[0], "w", "width"), (axes[1], "h", "height")):
        for j, diff in enumerate(sets):
            ys, med, lo, hi = [], [], [], []
            for i, n in enumerate(names):
                s = data[n].get(diff)
                if not s or not s["frames"]:
                    continue
                ys.append(i - 0.4 + step * (j + 0.5))
                med.append(s[f"{side}_median"])
                lo.append(s[f"{side}_median"] - s[f"{side}_p10"])
                hi.append(s[f"{side}_p90"] - s[f"{side}_median"])
            ax.errorbar(
                med, ys, xerr=[lo, hi], fmt="o", ms=4, capsize=2, color=colours[diff], label=diff
            )
        ax.axvline(0.0, color="black", lw=0.8)
        ax.set_xlabel(f"log({title} / true {title}), median and 10-90 % range")
        ax.grid(alpha=0.3, axis="x")
    axes[0].set_yticks(range(len(names)), names)
    axes[0].invert_yaxis()
    axes[1].legend(fontsize=8)
    fig.suptitle(
        "Box extents on the drone against the true box (-0.1: 10 % too small, depth ~10 % too far)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# -- trajectories ----------------------------------------------------------------------------

#: Line styles of the trajectory series (matplotlib colours), the same in every figure.
SERIES_STYLE = {
    "truth": {"color": "black", "lw": 1.6},
    "raw cue": {"color": "#999999", "lw": 0.8, "ls": "none", "marker": ".", "ms": 2.5},
    "EKF": {"color": "#dd8452", "lw": 1.2},
    "RTS": {"color": "#4c72b0", "lw": 1.4},
}
_FALLBACK = ("#55a868", "#c44e52", "#8172b3", "#937860")
CAMERA_FRAME = "camera frame: x right, y down, z forward"


@dataclass(frozen=True)
class Series:
    """One trajectory to draw: per-frame time (s) and position (T, 3) in the camera frame
    (metres); ``sigma`` (T, 3) metres draws a 1-σ band where given."""

    name: str
    t_s: np.ndarray
    xyz_m: np.ndarray
    sigma_m: np.ndarray | None = None


def raw_cue_series(columns: dict[str, np.ndarray], k: dict[str, float]) -> Series:
    """The unfiltered depth cue z = f_y H / h back-projected through the box centre:
    X = (u − c_x) z / f_x, Y = (v − c_y) z / f_y (the track before refinement)."""
    z = np.asarray(columns["z_cue"], float)
    x = (np.asarray(columns["u"], float) - k["cx"]) * z / k["fx"]
    y = (np.asarray(columns["v"], float) - k["cy"]) * z / k["fy"]
    return Series("raw cue", np.asarray(columns["time_s"], float), np.column_stack([x, y, z]))


def table_series(name: str, columns: dict[str, np.ndarray]) -> Series:
    """A refined trajectory from the columns of a trajectory table (X, Y, Z, sigma_*)."""
    xyz = np.column_stack([np.asarray(columns[c], float) for c in ("X", "Y", "Z")])
    sig = np.column_stack([np.asarray(columns[f"sigma_{c}"], float) for c in ("X", "Y", "Z")])
    return Series(name, np.asarray(columns["time_s"], float), xyz, sig)


def _style(name: str, i: int) -> dict[str, Any]:
    return dict(SERIES_STYLE.get(name, {"color": _FALLBACK[i % len(_FALLBACK)], "lw": 1.2}))


def trajectory_figures(
    series: list[Series], stem: Path, title: str, formats: tuple[str, ...] = ("png", "svg")
) -> list[Path]:
    """Three figures of the same trajectories, each as PNG and SVG:

    - ``<stem>_3d``: the path in 3D (camera at the origin);
    - ``<stem>_axes``: X, Y, Z over time with 1-σ bands, and, where a ``truth`` series is
      given, each series' error per axis;
    - ``<stem>_views``: top (X–Z) and side (Z–Y, y down) views.
    """
    plt = _pyplot()
    stem.parent.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig: Any, suffix: str) -> None:
        fig.tight_layout()
        for ext in formats:
            path = stem.with_name(f"{stem.name}_{suffix}.{ext}")
            fig.savefig(path, dpi=120)
            written.append(path)
        plt.close(fig)

    fig = plt.figure(figsize=(6.4, 5.2))
    ax = fig.add_subplot(projection="3d")
    for i, s in enumerate(series):
        st = _style(s.name, i)
        # Plotted as (X, Z, −Y) so "up" in the figure is up in the world (y points down).
        ax.plot(s.xyz_m[:, 0], s.xyz_m[:, 2], -s.xyz_m[:, 1], label=s.name, **st)
    ax.scatter([0], [0], [0], color="red", marker="^", s=30, label="camera")
    ax.set_xlabel("X, right (m)")
    ax.set_ylabel("Z, forward (m)")
    ax.set_zlabel("−Y, up (m)")
    ax.set_title(f"{title}\n{CAMERA_FRAME}", fontsize=9)
    ax.legend(fontsize=7, loc="upper left")
    save(fig, "3d")

    truth = next((s for s in series if s.name == "truth"), None)
    rows = 2 if truth is not None else 1
    fig, axes = plt.subplots(rows, 3, figsize=(11, 3.0 * rows + 0.6), squeeze=False)
    for j, axis in enumerate("XYZ"):
        ax = axes[0][j]
        for i, s in enumerate(series):
            st = _style(s.name, i)
            ax.plot(s.t_s, s.xyz_m[:, j], label=s.name, **st)
            if s.sigma_m is not None:
                lo, hi = s.xyz_m[:, j] - s.sigma_m[:, j], s.xyz_m[:, j] + s.sigma_m[:, j]
                ax.fill_between(s.t_s, lo, hi, color=st["color"], alpha=0.18, lw=0)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"{axis} (m, camera frame)")
        ax.grid(alpha=0.3)
        if truth is not None:
            ax = axes[1][j]
            for i, s in enumerate(series):
                if s is truth:
                    continue
                err = _on_times(s, truth.t_s)[:, j] - truth.xyz_m[:, j]
                st = _style(s.name, i)
                ax.plot(truth.t_s, err, label=s.name, **st)
                if s.sigma_m is not None:
                    sig = _on_times(s, truth.t_s, sigma=True)[:, j]
                    ax.fill_between(truth.t_s, -sig, sig, color=st["color"], alpha=0.15, lw=0)
            ax.axhline(0, color="black", lw=0.6)
            ax.set_xlabel("time (s)")
            ax.set_ylabel(f"{axis} error (m)")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{title}: position per axis, 1-σ bands ({CAMERA_FRAME})", fontsize=9)
    save(fig, "axes")

    fig, (top, side) = plt.subplots(1, 2, figsize=(10, 4.2))
    for i, s in enumerate(series):
        st = _style(s.name, i)
        top.plot(s.xyz_m[:, 0], s.xyz_m[:, 2], label=s.name, **st)
        side.plot(s.xyz_m[:, 2], s.xyz_m[:, 1], label=s.name, **st)
    for ax in (top, side):
        ax.plot([0], [0], "r^", ms=7, label="camera")
        ax.grid(alpha=0.3)
        ax.set_aspect("equal", adjustable="datalim")
    top.set_xlabel("X, right (m)")
    top.set_ylabel("Z, forward (m)")
    top.set_title("top view (X–Z)", fontsize=9)
    side.set_xlabel("Z, forward (m)")
    side.set_ylabel("Y, down (m)")
    side.invert_yaxis()  # y points down: up in the figure is up in the world
    side.set_title("side view (Z–Y)", fontsize=9)
    top.legend(fontsize=7)
    fig.suptitle(f"{title} ({CAMERA_FRAME})", fontsize=9)
    save(fig, "views")
    return written


def _on_times(s: Series, t_s: np.ndarray, sigma: bool = False) -> np.ndarray:
    """``s`` at times ``t_s`` (its own samples where they match; NaN where it has none)."""
    values = s.sigma_m if sigma and s.sigma_m is not None else s.xyz_m
    out = np.full((len(t_s), 3), np.nan)
    idx = np.searchsorted(s.t_s, t_s)
    ok = (idx < len(s.t_s)) & (np.abs(s.t_s[np.minimum(idx, len(s.t_s) - 1)] - t_s) < 1e-6)
    out[ok] = values[idx[ok]]
    return out
