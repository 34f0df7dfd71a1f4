"""Figure style shared by the report's plots: legible in print, no display needed.

Figures are made with the object-oriented API on an Agg canvas
(:func:`new_figure`), never through ``pyplot``, so nothing depends on the
process's backend or on a display, and no global figure list grows.
"""

from __future__ import annotations

import functools

import matplotlib
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from piezoctl.paper import PAPER_NAMES as NAMES

#: rcParams for every report figure: 9-10 pt text at print size, 1.2 pt lines.
STYLE = {
    "font.size": 10.0,
    "axes.titlesize": 10.5,
    "axes.labelsize": 10.0,
    "xtick.labelsize": 9.0,
    "ytick.labelsize": 9.0,
    "legend.fontsize": 8.5,
    "legend.framealpha": 0.85,
    "lines.linewidth": 1.2,
    "axes.linewidth": 0.8,
    "axes.grid": True,
    "grid.linewidth": 0.5,
    "grid.alpha": 0.4,
    "axes.formatter.useoffset": False,
    "axes.formatter.limits": (-4, 5),
    "path.simplify": True,
    "path.simplify_threshold": 0.2,
    "agg.path.chunksize": 20000,
    "svg.fonttype": "none",
    "pdf.fonttype": 42,
}

#: Colours of the paper's controllers; others take the cycle.
COLORS = {"emk": "#d62728", "observer": "#1f77b4", "proposed": "#2ca02c", "reference": "#222222"}
_CYCLE = ["#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf", "#ff7f0e"]

#: Axis labels, with units.
T_LABEL = "time t (s)"
X_LABEL = "position (µm)"
E_LABEL = "tracking error e (µm)"
U_LABEL = "control input u (V)"


def color(controller: str) -> str:
    """A stable colour for a controller name."""
    if controller in COLORS:
        return COLORS[controller]
    return _CYCLE[sum(map(ord, controller)) % len(_CYCLE)]


def display_name(controller: str) -> str:
    """The paper's name of a controller (``observer`` -> ``observer-based``)."""
    return NAMES.get(controller, controller)


def styled(func):
    """Decorator: build the figure under :data:`STYLE`."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(STYLE):
            return func(*args, **kwargs)

    return wrapper


def new_figure(width_in: float = 7.5, height_in: float = 5.5, *, left_in: float = 0.85, right_in: float = 0.2,
               top_in: float = 0.35, bottom_in: float = 0.55, hspace: float = 0.12, wspace: float = 0.3) -> Figure:
    """A Figure on an Agg canvas, size and margins in inches.

    The margins are fixed rather than computed by a layout engine: constrained
    layout costs a second drawing pass per figure, half the report's time.
    ``hspace`` and ``wspace`` are fractions of the mean axes height and width.
    """
    fig = Figure(figsize=(width_in, height_in))
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=left_in / width_in, right=1.0 - right_in / width_in, bottom=bottom_in / height_in,
                        top=1.0 - top_in / height_in, hspace=hspace, wspace=wspace)
    return fig
