"""``check``: stability margins and the amplifier envelope of a config's gain sets."""

from __future__ import annotations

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
    head = (f"{g.controller}: {word}, spectral radius {format_radius(g.spectral_radius)} (margin {g.margin:.3g}) "
            f"on the nominal model, {format_radius(g.spectral_radius_true_plant)} on the stage's plant; ")
    if g.stable_true_plant:
        return head + f"steady error to a {_sci(drift_v_s2)} V/s² drift {round(g.steady_drift_error_um, 3) + 0.0:.3f} µm"
    return head + "no steady state"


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
    reasons += [f"the reference at {e.omega_rad_s:g} rad/s cannot be reached (u leaves the amplifier input "
                f"by {-e.headroom_v:.2f} V)" for e in report.envelope if not e.ok]
    if not reasons:
        n = len(report.gains)
        return (f"ok: {n} gain set{'s' if n != 1 else ''} stable at ΔT = {report.dt_s:g} s "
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
