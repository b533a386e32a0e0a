"""Draws docs/orientation.png: ctflow's slice and projection convention (run: python docs/orientation.py)."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def main() -> None:
    fig, ax = plt.subplots(figsize=(5.2, 5.2), dpi=110)
    n = 8
    for k in range(n + 1):  # the slice's pixel grid; row 0 on top
        ax.plot([-1, 1], [-1 + 2 * k / n] * 2, color="0.85", lw=0.6)
        ax.plot([-1 + 2 * k / n] * 2, [-1, 1], color="0.85", lw=0.6)
    ax.text(-1.0, 1.04, "row 0, column 0", fontsize=8, va="bottom")
    ax.text(1.0, -1.06, f"row {n - 1}, column {n - 1}", fontsize=8, va="top", ha="right")
    ax.annotate("", (1.35, 0), (-1.35, 0), arrowprops=dict(arrowstyle="->", lw=1.2))
    ax.annotate("", (0, 1.35), (0, -1.35), arrowprops=dict(arrowstyle="->", lw=1.2))
    ax.text(1.38, 0.02, "x  (columns grow)", fontsize=9, va="bottom")
    ax.text(0.03, 1.38, "y  (rows shrink)", fontsize=9)
    th = np.radians(30)
    u = np.array([np.cos(th), np.sin(th)])
    d = np.array([-np.sin(th), np.cos(th)])
    c = 1.75 * d  # the detector, beyond the slice along the rays
    ax.plot(*np.c_[c - 1.3 * u, c + 1.3 * u], color="C0", lw=3)
    ax.annotate("", c + 1.3 * u, c + 0.6 * u, arrowprops=dict(arrowstyle="->", color="C0", lw=1.5))
    ax.text(*(c + 1.35 * u), "detector columns\ns = x cos θ + y sin θ", color="C0", fontsize=8)
    for off in (-0.8, 0.0, 0.8):
        p = off * u - 1.6 * d
        ax.annotate("", p + 3.2 * d, p, arrowprops=dict(arrowstyle="->", color="C1", lw=0.8, alpha=0.8))
    ax.text(*(-0.5 * u - 1.75 * d), "rays along (−sin θ, cos θ)", color="C1", fontsize=8, ha="right")
    a = np.linspace(0, th, 20)
    ax.plot(0.55 * np.cos(a), 0.55 * np.sin(a), color="C3")
    ax.text(0.6, 0.12, "θ: counter-clockwise", color="C3", fontsize=8)
    ax.set_xlim(-2.3, 2.6)
    ax.set_ylim(-2.3, 2.6)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title("ctflow's slice convention (ASTRA's, algotom's, TomoPy's)", fontsize=10)
    fig.savefig(Path(__file__).with_name("orientation.png"), bbox_inches="tight")


if __name__ == "__main__":
    main()
