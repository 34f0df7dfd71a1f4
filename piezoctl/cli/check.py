"""``check``: stability margins and the amplifier envelope of a config's gain sets."""

from __future__ import annotations

import math
from typing import Annotated

import typer

from piezoctl.cli.app import ConfigArg, ControllerName, app, fail, load
from piezoctl.errors import PiezoctlError


def format_radius(r: float) -> str:
    """A spectral radius to 4 significant digits, never rounded across 1."""
    digits = 4
    while r < 1.0 and float(f"{r:.{digits}g}") >= 1.0 and digits < 12:
        digits += 1
    return f"{r:#.{digits}g}".rstrip(".")


def _sci(x: float) -> str:
    """A number as ``1e5`` rather than ``100000`` or ``1e+05``."""
    mant, _, exp = f"{x:.3g}".partition("e")
    return f"{mant}e{int(exp)}" if exp else mant


def _gain_line(g, drift_v_s2: float) -> str:
    """One plain line for a GainCheck."""
    if not g.stable:
        word = "UNSTABLE"
    elif not g.stable_true_plant:
        word = "STABLE on the nominal model but UNSTABLE on the stage's plant"
    else:
        word = "STABLE"
    small = ""
    if g.spectral_radius_small_signal != g.spectral_radius_true_plant:
        small = (f" ({format_radius(g.spectral_radius_small_signal)} with its small-signal "
                 f"b = {_sci(g.b_small)})")
    head = (f"{g.controller}: {word}, spectral radius {format_radius(g.spectral_radius)} (margin {g.margin:.3g}) "
            f"on the nominal model, {format_radius(g.spectral_radius_true_plant)} on the stage's plant{small}; ")
    if g.stable_true_plant:
        e_um = round(g.steady_drift_error_um, 3) + 0.0
        return head + f"steady error to a {_sci(drift_v_s2)} V/s² drift {e_um:.3f} µm"
    return head + "no steady state"


def _bound_line(g) -> str:
    """The learning's gain on r within one sample against what each plant tolerates."""
    nominal, stage, small = (f"{b:,.0f}".replace(",", " ") for b in g.kpkq_bound)
    exceeds = [name for name, b in zip(("nominal model", "stage's plant", "small-signal b"), g.kpkq_bound,
                                       strict=True) if g.kpkq >= b]
    tail = f": EXCEEDS the bound on the {', '.join(exceeds)}" if exceeds else ""
    kpkq = f"{g.kpkq:,.0f}".replace(",", " ") if g.kpkq >= 100 else f"{g.kpkq:.3g}"
    return (f"  {g.controller}'s learning gain on r within one sample κp·kq = {kpkq}"
            f"; the per-sample loop is stable up to {nominal} on the nominal model, {stage} on the "
            f"stage's plant, {small} with its small-signal b{tail}")


def _learning_line(c) -> str:
    """One plain line for a LearningCheck."""
    whole = ", a whole number of samples" if c.whole_sample_period else ""
    head = f"  learning memory of {c.controller} at {c.omega_rad_s:g} rad/s (T = {c.period_samples:.2f} ΔT{whole}): "
    filt = f"q_filter_hz = {c.q_filter_hz:g}" if c.q_filter_hz else "no Q-filter"
    other = (f"q_filter_hz: {c.other_q_filter_hz:g}" if c.other_q_filter_hz else "without the Q-filter")
    if not c.divergent:
        return (head + f"decays every period with {filt} (largest growth factor {c.growth:.5f} per period, at "
                f"{c.growth_hz:.0f} Hz, {c.growth_plant}); {other}: {c.other_growth:.5f}")
    periods = math.log(2.0) / math.log(c.growth)
    seconds = periods * c.period_samples * c.dt_s
    if c.other_growth <= 1.0 + 1e-9:
        fix = f"{other} fixes it (largest growth factor {c.other_growth:.5f} per period)"
    else:
        fix = f"{other} does not fix it either ({c.other_growth:.5f}); lower q_filter_hz"
    return (head + f"STABLE per sample but SLOWLY DIVERGENT per period: with {filt} the memory grows "
            f"{100 * (c.growth - 1):.3g} % per period at {c.growth_hz:.0f} Hz ({c.growth_plant}), doubling every "
            f"{periods:.0f} periods ({seconds:.0f} s); {fix}")


def _envelope_line(e, amp: tuple[float, float]) -> str:
    """One plain line for an EnvelopeCheck."""
    verdict = "fits" if e.ok else "does NOT fit"
    return (f"reference at {e.omega_rad_s:g} rad/s needs u in {e.u_min_v:.2f}..{e.u_max_v:.2f} V: {verdict} "
            f"the amplifier input {amp[0]:g}..{amp[1]:g} V, headroom {e.headroom_v:.2f} V")


def _verdict(report) -> str:
    """The last line of ``check``: all good, or every reason it is not."""
    reasons = [f"{g.controller} is unstable (spectral radius {format_radius(g.spectral_radius)} on the nominal model)"
               for g in report.gains if not g.stable]
    reasons += [f"{g.controller} is unstable on the stage's plant (spectral radius "
                f"{format_radius(g.spectral_radius_true_plant)})" for g in report.gains if g.stable and not g.ok]
    reasons += [f"{c.controller}'s learning memory grows {100 * (c.growth - 1):.3g} % per period at "
                f"{c.omega_rad_s:g} rad/s ({c.fix} stops it)"
                for c in report.learning if c.divergent]
    reasons += [f"the reference at {e.omega_rad_s:g} rad/s cannot be reached (u leaves the amplifier input "
                f"by {-e.headroom_v:.2f} V)" for e in report.envelope if not e.ok]
    if not reasons:
        n = len(report.gains)
        memory = " (and the learning memory per period)" if report.learning else ""
        return (f"ok: {n} gain set{'s' if n != 1 else ''} stable at ΔT = {report.dt_s:g} s{memory} "
                f"and the reference fits the amplifier at every ω")
    return "check failed: " + "; ".join(reasons)


@app.command()
def check(
    config: ConfigArg = None,
    controller: Annotated[ControllerName | None, typer.Option(
        "--controller", "-c", help="Check only this gain set. Default: every gain set of the config.")] = None,
) -> None:
    """Check each gain set's stability at the config's ΔT and the reference against the amplifier; runs nothing."""
    from piezoctl.experiment.check import check_config

    try:
        cfg, _ = load(config)
        report = check_config(cfg, None if controller is None else [controller.value])
    except PiezoctlError as exc:
        fail(exc)
    typer.echo(f"{cfg.source or 'the embedded paper set-up'}, ΔT = {cfg.dt_s:g} s")
    for g in report.gains:
        typer.echo(_gain_line(g, report.drift_v_s2))
        if g.kpkq_bound:
            typer.echo(_bound_line(g))
    for c in report.learning:
        typer.echo(_learning_line(c))
    for e in report.envelope:
        typer.echo(_envelope_line(e, report.amplifier_input_v))
    typer.echo(f"(u is the nominal model's inverse with the {_sci(report.drift_v_s2)} V/s² drift offset, "
               "without the hysteresis feedforward, which needs a calibration)")
    typer.echo(_verdict(report))
    if not report.ok:
        raise typer.Exit(code=1)


def warn_if_unstable(cfg, controller: str) -> bool:
    """Run ``check`` on one gain set; print one warning line on stderr if it is unstable.

    Returns whether the set passed.  ``simulate`` and ``compare`` warn and run
    anyway; ``track`` refuses (see :mod:`piezoctl.session.supervisor`).
    """
    from piezoctl.experiment.check import check_gain_set

    gc = check_gain_set(cfg, controller)
    if not gc.ok:
        typer.echo(f"warning: {controller} is unstable at ΔT = {cfg.dt_s:g} s: spectral radius "
                   f"{format_radius(gc.spectral_radius)} on the nominal model, "
                   f"{format_radius(gc.spectral_radius_true_plant)} on the stage's plant; "
                   "running anyway (see `piezoctl check`)", err=True)
    return gc.ok


def warn_if_memory_grows(cfg, controller: str, omega_rad_s: float) -> bool:
    """Print one warning line on stderr if a learning set's memory grows period by period at ω.

    Returns whether it does not.  Such a set is fine for a run of seconds and
    drifts off over minutes; ``simulate`` and ``compare`` warn and run.
    """
    from piezoctl.config.loader import gain_set
    from piezoctl.experiment.check import check_gain_set, check_learning

    if gain_set(cfg, controller).controller != "proposed" or not check_gain_set(cfg, controller).ok:
        return True
    c = check_learning(cfg, controller, omega_rad_s)
    if c.divergent:
        typer.echo(f"warning: {controller}'s learning memory grows {100 * (c.growth - 1):.3g} % per period at "
                   f"{omega_rad_s:g} rad/s ({c.growth_hz:.0f} Hz; stable per sample, slowly divergent per "
                   f"period); fine for seconds, not for minutes: set {c.fix} (see `piezoctl check`)", err=True)
    return not c.divergent
