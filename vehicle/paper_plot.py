"""Figures 3-5 of the paper from a run of vehicle.paper (needs the plot extra)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from vehicle.paper import CSV_COLUMNS  # noqa: E402


def plot_paper(rows: list[tuple[float, ...]], path: Path, title: str = "", z_ref_m: float = 1.0) -> None:
    col = {name: [r[i] for r in rows] for i, name in enumerate(CSV_COLUMNS)}
    t = col["t"]
    fig, axes = plt.subplots(3, 1, figsize=(8, 10), sharex=True)
    ax = axes[0]
    for name, label in (("roll", "roll φ"), ("pitch", "pitch θ"), ("yaw", "yaw ψ")):
        ax.plot(t, col[name], label=label)
    ax.set_ylabel("angle (rad)")
    ax.set_title("Attitude (paper Fig. 3)")
    ax.legend()
    ax.grid(True)
    ax = axes[1]
    for name in ("u1", "u2", "u3", "u4"):
        ax.plot(t, col[name], label=name)
    ax.set_ylabel("u1, u2, u3 (N); u4 (N·m)")
    ax.set_title("Control inputs (paper Fig. 4)")
    ax.legend()
    ax.grid(True)
    ax = axes[2]
    ax.plot(t, col["z"], label="z (NED, down)")
    ax.axhline(z_ref_m, color="k", linestyle="--", linewidth=0.8, label="z_d")
    ax.set_ylabel("z (m)")
    ax.set_xlabel("t (s)")
    ax.set_title("Altitude (paper Fig. 5)")
    ax.legend()
    ax.grid(True)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
