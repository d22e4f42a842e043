"""Figures of the studies and benchmarks (matplotlib, written as PNG).

Each function draws one figure from numbers already computed elsewhere and writes it to
``path``; none computes a label or a metric. matplotlib is imported on first use, with
the non-interactive Agg backend.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
