"""Figures 3-5 of the paper from a run of vehicle.paper (needs the plot extra)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from vehicle.paper import CSV_COLUMNS  # noqa: E402


# per panel, top to bottom: title, y label, (column, legend label) pairs, and
# whether it shows the altitude reference z_d
PANELS = (
    ("Attitude (paper Fig. 3)", "angle (rad)", (("roll", "roll φ"), ("pitch", "pitch θ"), ("yaw", "yaw ψ")), False),
    ("Control inputs (paper Fig. 4)", "u1, u2, u3 (N); u4 (N·m)", tuple((u, u) for u in ("u1", "u2", "u3", "u4")),
     False),
    ("Altitude (paper Fig. 5)", "z (m)", (("z", "z (NED, down)"),), True),
)


def plot_paper(rows: list[tuple[float, ...]], path: Path, title: str = "", z_ref_m: float = 1.0) -> None:
    col = {name: [r[i] for r in rows] for i, name in enumerate(CSV_COLUMNS)}
    t = col["t"]
    fig, axes = plt.subplots(len(PANELS), 1, figsize=(8, 10), sharex=True)
    for ax, (panel_title, ylabel, lines, with_z_ref) in zip(axes, PANELS):
        for name, label in lines:
            ax.plot(t, col[name], label=label)
        if with_z_ref:
            ax.axhline(z_ref_m, color="k", linestyle="--", linewidth=0.8, label="z_d")
        ax.set_ylabel(ylabel)
        ax.set_title(panel_title)
        ax.legend()
        ax.grid(True)
    axes[-1].set_xlabel("t (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
