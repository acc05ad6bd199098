"""Shared matplotlib helpers for the reports (figures only take computed data)."""
from __future__ import annotations

from pathlib import Path


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (imported on first use, not at import)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, out: Path, name: str) -> str:
    """Write ``fig`` as ``out/name`` (PNG), close it, return the file name."""
    fig.tight_layout()
    fig.savefig(out / name, dpi=110)
    pyplot().close(fig)
    return name


def force_limit_lines(ax, cont_n: float, peak_n: float) -> None:
    """The L1500 continuous (dashed) and peak (dotted) axle force limits, both signs."""
    for lim, style, name in ((cont_n, "--", "continuous"), (peak_n, ":", "peak")):
        ax.axhline(lim, color="k", ls=style, lw=1, label=f"L1500 {name} ±{lim:.0f} N")
        ax.axhline(-lim, color="k", ls=style, lw=1)
