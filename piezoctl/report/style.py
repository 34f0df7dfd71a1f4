"""Figure style shared by the report's plots: legible in print, no display needed.

Figures are made with the object-oriented API on an Agg canvas
(:func:`new_figure`), never through ``pyplot``, so nothing depends on the
process's backend or on a display, and no global figure list grows.
"""

from __future__ import annotations

import functools

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from piezoctl.paper import PAPER_NAMES as NAMES

#: Resolution of every report figure, dots per inch: 1000 px across the widest (10 in), the width the
#: page shows it at (a 1100 px column), so it is drawn at its displayed size instead of being drawn at
#: 1200 px and scaled down by the browser; 9 pt text is 12.5 px.  A third fewer pixels to rasterise and
#: encode than 120 dpi (~9 % of a figure's drawing).  Figures are made at it, so the legend placement
#: measures the text the saved image shows (and matplotlib's text-metrics cache serves the final drawing).
DPI = 100

#: rcParams for every report figure, in force while it is made and while it is drawn: 9-10 pt text at
#: print size, 1.2 pt lines.  Titles sit at the top of their axes (``axes.titley``) instead of above
#: whatever is drawn there, found by measuring every tick label of the axes at every draw: nothing is
#: drawn above the report's axes, and that search cost ~15 % of the drawing time.  Glyphs are not hinted
#: (``text.hinting``): running the font's TrueType hinting program for every glyph cost ~10 % of a
#: figure, for text that anti-aliasing renders as legibly without it.
STYLE = {
    "font.size": 10.0,
    "axes.titlesize": 10.5,
    "axes.titley": 1.0,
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
    "text.hinting": "no_hinting",
    "svg.fonttype": "none",
    "pdf.fonttype": 42,
}

#: Colours of the paper's controllers; others take the cycle.  A controller has one colour in every figure.
COLORS = {"emk": "#d62728", "observer": "#1f77b4", "proposed": "#2ca02c", "reference": "#222222"}
_CYCLE = ["#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf", "#ff7f0e"]
#: Colours of the reference angular velocities, in increasing ω; none is a paper controller's colour.
OMEGA_PALETTE = ["#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f", "#393b79",
                 "#637939", "#843c39"]
#: Colours of the parts of u (tracking figures, where ω has no colour).
PART_COLORS = {"u1": "#555555", "u2": "#ff7f0e", "u3": "#6a3d9a"}
_OMEGA_COLORS: dict[float, str] = {}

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


def set_omegas(omegas) -> None:
    """Fix the colour of each ω (rad/s) a report shows: the palette in increasing ω.

    Called once per report before any figure is drawn, so an ω has the same
    colour in every figure of the page (the workers that draw them inherit it).
    """
    _OMEGA_COLORS.clear()
    for i, w in enumerate(sorted({float(w) for w in omegas})):
        _OMEGA_COLORS[w] = OMEGA_PALETTE[i % len(OMEGA_PALETTE)]


def omega_color(omega_rad_s: float) -> str:
    """The colour of one ω (rad/s): fixed by :func:`set_omegas`, else the next free one."""
    w = float(omega_rad_s)
    if w not in _OMEGA_COLORS:
        _OMEGA_COLORS[w] = OMEGA_PALETTE[len(_OMEGA_COLORS) % len(OMEGA_PALETTE)]
    return _OMEGA_COLORS[w]


def display_name(controller: str) -> str:
    """The paper's name of a controller (``observer`` -> ``observer-based``)."""
    return NAMES.get(controller, controller)


def styled(func):
    """Decorator: build the figure under :data:`STYLE`."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(STYLE):  # type: ignore[arg-type]  # rcParams keys are a Literal
            return func(*args, **kwargs)

    return wrapper


def new_figure(width_in: float = 7.5, height_in: float = 5.5, *, left_in: float = 0.85, right_in: float = 0.2,
               top_in: float = 0.35, bottom_in: float = 0.55, hspace: float = 0.12, wspace: float = 0.3) -> Figure:
    """A Figure on an Agg canvas at :data:`DPI`, size and margins in inches.

    The margins are fixed rather than computed by a layout engine: constrained
    layout costs a second drawing pass per figure, half the report's time.
    ``hspace`` and ``wspace`` are fractions of the mean axes height and width.
    """
    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=left_in / width_in, right=1.0 - right_in / width_in, bottom=bottom_in / height_in,
                        top=1.0 - top_in / height_in, hspace=hspace, wspace=wspace)
    return fig


#: Legend positions tried inside the axes, best first.
_CORNERS = ("upper right", "upper left", "lower right", "lower left", "center right", "center left",
            "upper center", "lower center")


def _data_points(ax) -> np.ndarray:
    """Display coordinates of the axes' lines (densified) and of filled areas (outline and inside), (N, 2)."""
    pts = []
    for line in ax.get_lines():
        xy = np.asarray(line.get_xydata(), dtype=float)
        if xy.size == 0 or not line.get_visible():
            continue
        xy = ax.transData.transform(xy)
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        if line.get_linestyle() not in ("None", "none", "", " ") and 1 < len(xy) < 2000:
            seg = np.linspace(0.0, 1.0, 24)[:, None, None]
            xy = (xy[:-1] * (1 - seg) + xy[1:] * seg).reshape(-1, 2)
        pts.append(xy)
    if ax.collections:  # filled areas (bands): their outline and a grid of points inside them
        box = ax.get_window_extent()
        gx, gy = np.meshgrid(np.linspace(box.x0, box.x1, 60), np.linspace(box.y0, box.y1, 40))
        grid = np.column_stack([gx.ravel(), gy.ravel()])
        for coll in ax.collections:
            for path in coll.get_paths():
                path = coll.get_transform().transform_path(path)
                v = path.vertices
                pts.append(v[np.all(np.isfinite(v), axis=1)])
                pts.append(grid[path.contains_points(grid)])
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def _corner_box(ax, loc: str, width: float, height: float, pad: float):
    """Display-space box ``(x0, y0, x1, y1)`` a legend of that size takes at ``loc`` inside ``ax``."""
    box = ax.get_window_extent()
    vert, _, horiz = loc.partition(" ") if " " in loc else ("center", "", loc)
    if loc in ("center right", "center left"):
        vert, horiz = "center", loc.split()[1]
    elif loc in ("upper center", "lower center"):
        vert, horiz = loc.split()[0], "center"
    x0 = {"left": box.x0 + pad, "right": box.x1 - pad - width, "center": 0.5 * (box.x0 + box.x1 - width)}[horiz]
    y0 = {"lower": box.y0 + pad, "upper": box.y1 - pad - height, "center": 0.5 * (box.y0 + box.y1 - height)}[vert]
    return x0, y0, x0 + width, y0 + height


def _count_inside(points: np.ndarray, box) -> int:
    x0, y0, x1, y1 = box
    inside = (points[:, 0] >= x0 - 2) & (points[:, 0] <= x1 + 2) & (points[:, 1] >= y0 - 2) & (points[:, 1] <= y1 + 2)
    return int(np.count_nonzero(inside))


def place_legend(ax, *, raise_top: bool = True, **kwargs):
    """A legend in a corner of ``ax`` that covers no data, chosen from the data drawn.

    Measures the legend once, then tries the corners (:data:`_CORNERS`); if
    every one covers data, raises the top of the y-axis (up to three times,
    25 % of the span each) to free the upper corners, and failing that puts
    the legend outside, right of the axes.  Call it after everything is drawn
    and the limits are set.

    Returns
    -------
    matplotlib.legend.Legend or None
        None when nothing in ``ax`` has a label.
    """
    handles, labels = ax.get_legend_handles_labels()
    if not handles:
        return None
    renderer = ax.figure.canvas.get_renderer()
    leg = ax.legend(loc="upper right", **kwargs)
    ext = leg.get_window_extent(renderer)
    pad = leg.borderaxespad * renderer.points_to_pixels(leg._fontsize)
    for attempt in range(4 if raise_top else 1):
        ax.get_xlim(), ax.get_ylim()  # settle autoscaling and the aspect before reading positions
        ax.apply_aspect()
        points = _data_points(ax)
        for loc in _CORNERS:
            if _count_inside(points, _corner_box(ax, loc, ext.width, ext.height, pad)) == 0:
                leg.set_loc(loc)  # the legend measured: moved, not made again (a legend costs ~4 ms to build)
                return leg
        if attempt < 3 and raise_top:
            lo, hi = ax.get_ylim()
            if ax.get_yscale() == "log":
                ax.set_ylim(lo, hi * (hi / lo) ** 0.25)
            else:
                ax.set_ylim(lo, hi + 0.25 * (hi - lo))
    leg.remove()
    return ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)
