"""Figures of the model: identification (Bode, coherence) and calibration (Figures 1-3).

Every function takes data objects from :mod:`piezoctl.report.loaders` (or
:class:`~piezoctl.report.openloop.OpenLoop`) and returns a
:class:`matplotlib.figure.Figure`; nothing is shown or saved here.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

from piezoctl.report.decimate import minmax_envelope
from piezoctl.report.loaders import FrfData, HysteresisData
from piezoctl.report.openloop import OpenLoop
from piezoctl.report.style import T_LABEL, new_figure, omega_color, place_legend, styled
from piezoctl.units import UM_PER_V


def magnitude_db(h: np.ndarray) -> np.ndarray:
    """20 log10 |h|, dB."""
    return 20.0 * np.log10(np.maximum(np.abs(h), 1e-300))


def phase_deg(h: np.ndarray) -> np.ndarray:
    """Unwrapped phase of h, degrees."""
    return np.degrees(np.unwrap(np.angle(h)))


@styled
def bode_figure(frf: FrfData) -> Figure:
    """Measured frequency response with the fitted model, and the coherence.

    Parameters
    ----------
    frf : FrfData
        ``freq_hz`` (Hz), ``measured`` and ``fitted`` (sensor V per V),
        ``coherence`` (0..1).

    Returns
    -------
    Figure
        Magnitude (dB), phase (degrees) and coherence against frequency (Hz,
        log axis); the fit band shaded where the attributes give it.
    """
    n = 3 if frf.coherence is not None else 2
    fig = new_figure(7.5, 2.3 * n + 0.6)
    axes = fig.subplots(n, 1, sharex=True)
    f = frf.freq_hz
    axes[0].plot(f, magnitude_db(frf.measured), ls="none", marker=".", ms=4, color="#1f77b4", label="measured")
    axes[1].plot(f, phase_deg(frf.measured), ls="none", marker=".", ms=4, color="#1f77b4", label="measured")
    a = frf.attrs
    if frf.fitted is not None:
        fit = "fitted model"
        if all(isinstance(a.get(k), (int, float)) for k in ("a1", "a2", "b")):
            fit += f": b/(s² + a1 s + a2), a1 = {a['a1']:.4g} 1/s, a2 = {a['a2']:.4g} 1/s², b = {a['b']:.4g} 1/s²"
        axes[0].plot(f, magnitude_db(frf.fitted), color="#d62728", lw=1.6, label=fit)
        axes[1].plot(f, phase_deg(frf.fitted), color="#d62728", lw=1.6, label="fitted model")
    if frf.coherence is not None:
        axes[2].plot(f, frf.coherence, color="#2ca02c", lw=1.2, label="coherence")
        axes[2].set_ylim(0.0, 1.05)
        axes[2].set_ylabel("coherence γ² (–)")
    lo, hi = a.get("band_lo_hz"), a.get("band_hi_hz")
    if isinstance(lo, (int, float)) and isinstance(hi, (int, float)) and hi > lo:
        for ax in axes:
            ax.axvspan(lo, hi, color="#999999", alpha=0.12, lw=0)
        axes[0].plot([], [], color="#999999", alpha=0.3, lw=6, label=f"fit band {lo:g}–{hi:g} Hz")
    axes[0].set_ylabel("|G| (dB re 1 sensor V/V)")
    axes[1].set_ylabel("phase ∠G (°)")
    axes[0].set_title("frequency response: sensor V per amplifier-input V")
    axes[-1].set_xscale("log")
    axes[-1].set_xlabel("frequency f (Hz)")
    place_legend(axes[0], fontsize=7.5)
    place_legend(axes[1])
    return fig


@styled
def identify_traces_figure(traces: dict) -> Figure:
    """The identification experiment's input (V) and output (µm) against time (s)."""
    fig = new_figure(7.5, 4.4)
    axes = fig.subplots(2, 1, sharex=True)
    t = traces["t"]
    axes[0].plot(*minmax_envelope(t, traces["u"]), color="#444444", lw=0.6)
    axes[0].set_ylabel("input u (V)")
    axes[0].set_title("identification experiment")
    axes[1].plot(*minmax_envelope(t, traces["y"] * UM_PER_V), color="#1f77b4", lw=0.6)
    axes[1].set_ylabel("output x (µm)")
    axes[1].set_xlabel(T_LABEL)
    axes[1].set_xlim(t[0], t[-1])
    return fig


@styled
def calibration_loops_figure(calibration: OpenLoop | None, loops: Sequence[OpenLoop]) -> Figure:
    """Open-loop hysteresis loops, input (V) against output (µm) (Fig 1-2).

    Parameters
    ----------
    calibration : OpenLoop or None
        The averaged calibration loop of hysteresis.h5, drawn bold.
    loops : sequence of OpenLoop
        Loops at other ω (slow ones first, Fig 1; the run's ω, Fig 2).

    Returns
    -------
    Figure
        Left: the slow loops (ω ≤ the calibration's), which coincide if the
        dynamics are negligible; right: all of them, the loop widening with ω.
    """
    w_cal = calibration.omega_rad_s if calibration is not None else min((lp.omega_rad_s for lp in loops), default=1.0)
    slow = [lp for lp in loops if lp.omega_rad_s <= w_cal]
    panels = 2 if loops else 1
    fig = new_figure(4.2 * panels + 0.5, 4.3, wspace=0.08)
    axes = np.atleast_1d(fig.subplots(1, panels, sharey=True))
    groups = [("static loops (slow input)", slow), ("loops widening with ω", list(loops))] if loops \
        else [("calibration loop", [])]
    for ax, (title, group) in zip(axes, groups, strict=False):
        for lp in sorted(group, key=lambda x: x.omega_rad_s):
            ax.plot(lp.u_v, lp.y_um, color=omega_color(lp.omega_rad_s), lw=1.0,
                    label=f"{lp.omega_rad_s:g} rad/s ({lp.source})")
        if calibration is not None:
            ax.plot(calibration.u_v, calibration.y_um, color=omega_color(calibration.omega_rad_s), lw=1.8, ls="--",
                    label=f"{calibration.omega_rad_s:g} rad/s ({calibration.source})")
        ax.set_xlabel("input u (V)")
        ax.set_title(title)
    axes[0].set_ylabel("output x (µm)")
    for ax in axes:
        place_legend(ax, fontsize=7.5)
    return fig


def static_h_traces(hyst: HysteresisData, omega_rad_s: float, horizon_s: float,
                    points: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """H(t, ω) = h1(ω t mod 2π) of eq (6) on [0, horizon_s]: t (s) and H (µm)."""
    t = np.linspace(0.0, horizon_s, points)
    return t, hyst.table().H(np.mod(omega_rad_s * t, 2.0 * np.pi)) * UM_PER_V


@styled
def static_hysteresis_figure(hyst: HysteresisData, omegas: Sequence[float], horizon_s: float | None = None) -> Figure:
    """The periodic static hysteresis function H at several ω, one panel each (Fig 3).

    Parameters
    ----------
    hyst : HysteresisData
    omegas : sequence of float
        rad/s, drawn top to bottom in increasing order.
    horizon_s : float, optional
        Time span, s; default one period of the slowest ω.

    Returns
    -------
    Figure
        H (µm of output, h1 in sensor V × 10 µm/V) against t (s).
    """
    omegas = sorted({float(w) for w in omegas})
    horizon = horizon_s or 2.0 * np.pi / omegas[0]
    fig = new_figure(7.5, 1.5 * len(omegas) + 1.0, left_in=1.1, hspace=0.15)
    axes = np.atleast_1d(fig.subplots(len(omegas), 1, sharex=True, sharey=True))
    for ax, w in zip(axes, omegas, strict=True):
        t, h = static_h_traces(hyst, w, horizon)
        ax.plot(t, h, color=omega_color(w), lw=1.0, label=f"ω = {w:g} rad/s")
        ax.set_ylabel(f"ω = {w:g} rad/s\nH (µm)")
    axes[0].set_title("periodic static hysteresis function H(t, ω) = h1(ω t mod 2π), eq (6)")
    axes[-1].set_xlabel(T_LABEL)
    axes[-1].set_xlim(0.0, horizon)
    return fig
