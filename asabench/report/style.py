"""Plot style shared by every figure: one colour per method, Agg backend, paper-size fonts,
heatmaps with hatched "n/a" cells, and the placeholder written when a figure has no data."""

from __future__ import annotations

import os
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg", force=True)
import matplotlib.colors as mcolors  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from matplotlib.transforms import ScaledTranslation  # noqa: E402

DPI = 150
NO_DATA = "no data in registry for this figure"

# One colour per method, used by every figure (Tableau-like, colour-blind friendly enough).
METHOD_COLORS = {"ppo": "#4d4d4d", "na": "#8c564b", "nr": "#1f77b4", "atla": "#ff7f0e",
                 "nhybrid": "#2ca02c", "asa": "#d62728"}
# Attacks take the colour of the method whose adversary architecture they use.
ATTACK_STYLE = {
    "random-hybrid": (METHOD_COLORS["na"], ":", "o"), "random-obs": (METHOD_COLORS["na"], ":", "v"),
    "random-action": (METHOD_COLORS["na"], ":", "^"), "action": (METHOD_COLORS["nr"], "-", "s"),
    "obs": (METHOD_COLORS["atla"], "-", "D"), "naive-hybrid": (METHOD_COLORS["nhybrid"], "-", "P"),
    "hybrid": (METHOD_COLORS["asa"], "-", "X"), "mad": ("#9467bd", "--", "<"), "critic": ("#17becf", "--", ">"),
    "mad-hybrid": ("#9467bd", "-.", "*"), "critic-hybrid": ("#17becf", "-.", "h"),
    # the portfolio's strong attacks (asabench.portfolio)
    "mad-pgd": ("#6a3d9a", "--", "<"), "critic-pgd": ("#0e7c86", "--", ">"),
    "mad-pgd-hybrid": ("#6a3d9a", "-.", "*"), "critic-pgd-hybrid": ("#0e7c86", "-.", "h"),
    # (markers distinct over the portfolio's members: its figure colours by method, marks by attack)
    "sarsa-obs": ("#bcbd22", "--", "p"), "sarsa-hybrid": ("#bcbd22", "-.", "8"),
    "search-obs": ("#e377c2", "--", "1"), "search-action": ("#e377c2", "--", "2"),
    "search-hybrid": ("#e377c2", "-.", "d"), "co-trained": ("#000000", "-", "H"),
}

RC = {"font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8, "xtick.labelsize": 8,
      "ytick.labelsize": 8, "figure.dpi": DPI, "savefig.dpi": DPI, "axes.grid": True, "grid.alpha": 0.3,
      "axes.spines.top": False, "axes.spines.right": False}


@dataclass(frozen=True)
class FigureFile:
    """A PNG the report wrote; usable wherever a path is (``os.fspath``, ``open``, ``Path(...)``)."""

    path: Path
    figure: str
    task: str | None
    empty: bool
    caption: str = field(default="", compare=False)

    def __fspath__(self) -> str:
        return str(self.path)

    def __str__(self) -> str:
        return str(self.path)


def method_color(method: str) -> str:
    return METHOD_COLORS.get(method, "#7f7f7f")


def shades(color: str, n: int) -> list:
    """n shades of ``color``, light to dark (for lines per budget inside one method's panel)."""
    base = np.array(mcolors.to_rgb(color))
    if n <= 1:
        return [tuple(base)]
    out = []
    for t in np.linspace(-0.55, 0.45, n):
        out.append(tuple(base + (1 - base) * -t if t < 0 else base * (1 - t)))
    return out


def new_figure(ncols: int, width: float = 3.4, height: float = 2.9, nrows: int = 1, sharey: bool = False):
    with plt.rc_context(RC):
        fig, axes = plt.subplots(nrows, ncols, figsize=(width * ncols + 0.4, height * nrows + 0.5),
                                 squeeze=False, layout="constrained", sharey=sharey)
    return fig, list(axes.ravel())


def save(fig, path: Path, figure: str, task: str | None, caption: str, stamp: str = "") -> FigureFile:
    """Write the PNG; ``stamp`` (where the numbers came from) goes under it in small grey type, so a
    figure copied out of the report still says which cards and code versions produced it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with plt.rc_context(RC):
        if stamp:
            # Below the constrained layout's area; the tight bounding box takes it in.
            # 6 points lower: an "outside lower center" legend reaches the figure's bottom edge.
            below = fig.transFigure + ScaledTranslation(0, -6 / 72, fig.dpi_scale_trans)
            fig.text(0.995, 0.0, stamp, ha="right", va="top", fontsize=6, color="#777777", transform=below)
            fig.savefig(path, dpi=DPI, facecolor="white", bbox_inches="tight", pad_inches=0.06)
        else:
            fig.savefig(path, dpi=DPI, facecolor="white")
    plt.close(fig)
    return FigureFile(path, figure, task, False, caption)


def placeholder(path: Path, figure: str, task: str | None, title: str, caption: str = "", needs: str = "",
                stamp: str = "") -> FigureFile:
    """A readable PNG saying there is no data and what would fill it (so the index never shows a
    broken image, and a reader knows which command is missing)."""
    with plt.rc_context(RC):
        fig = plt.figure(figsize=(7.0, 1.8))
        fig.text(0.5, 0.72, title, ha="center", va="center", fontsize=11, weight="bold")
        fig.text(0.5, 0.46, NO_DATA, ha="center", va="center", fontsize=10, color="#a00000")
        if needs:
            fig.text(0.5, 0.2, textwrap.fill(needs, 95), ha="center", va="center", fontsize=7.5, color="#444444")
        fig.add_artist(Rectangle((0.01, 0.03), 0.98, 0.94, transform=fig.transFigure, fill=False,
                                 edgecolor="#999999", linestyle="--"))
    out = save(fig, path, figure, task, caption or NO_DATA, stamp)
    return FigureFile(out.path, figure, task, True, caption or NO_DATA)


def steps_axis(ax):
    """Environment steps as 50k, 1.5M, 200M: a shared "1e5" offset sits under the axis, where the
    x label of a panel row is, and collided with it."""
    from matplotlib.ticker import EngFormatter

    ax.xaxis.set_major_formatter(EngFormatter(sep=""))


def empty_panel(ax, text: str = "no data"):
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="#a00000")
    # Per-axis: clearing the ticks themselves would also clear them on panels sharing this y axis.
    ax.tick_params(left=False, bottom=False, labelleft=False, labelbottom=False)
    ax.grid(False)


def _text_color(rgba) -> str:
    r, g, b = rgba[:3]
    return "black" if 0.299 * r + 0.587 * g + 0.114 * b > 0.5 else "white"


def heatmap(ax, values: np.ndarray, rows: list, cols: list, cmap: str, norm, fmt, row_title: str,
            col_title: str):
    """Cells with numbers (``fmt``: a format spec or a callable); NaN cells hatched grey with "n/a".

    Rows are drawn bottom-up (row 0 at the bottom).  Returns the image (for a colour bar).
    """
    cm = plt.get_cmap(cmap).with_extremes(bad=(0, 0, 0, 0))
    data = np.ma.masked_invalid(values)
    im = ax.imshow(data, cmap=cm, norm=norm, aspect="auto", origin="lower")
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            v = values[i, j]
            if np.isfinite(v):
                ax.text(j, i, fmt(v) if callable(fmt) else format(v, fmt), ha="center", va="center", fontsize=8,
                        color=_text_color(cm(norm(v))))
            else:
                ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, facecolor="#e0e0e0", edgecolor="#9a9a9a",
                                       hatch="///", linewidth=0))
                ax.text(j, i, "n/a", ha="center", va="center", fontsize=8, color="#555555",
                        bbox=dict(boxstyle="round,pad=0.15", fc="#e0e0e0", ec="none"))
    ax.set_xticks(range(len(cols)), [f"{c:g}" for c in cols])
    ax.set_yticks(range(len(rows)), [f"{r:g}" for r in rows])
    ax.set_xlabel(col_title)
    ax.set_ylabel(row_title)
    ax.grid(False)
    for side in ("top", "right"):
        ax.spines[side].set_visible(True)
    return im


def fig_name(prefix: str, task: str | None) -> str:
    return f"{prefix}_{task}.png" if task else f"{prefix}.png"


def relpath(path, start) -> str:
    return os.path.relpath(os.fspath(path), os.fspath(start)).replace(os.sep, "/")
