"""The ``piezoctl`` command line: one thin function per subcommand.

Commands compute through :mod:`piezoctl.experiment` and write through
:mod:`piezoctl.io`; here we only parse options, print and map errors to exit
codes.  A user's mistake (a bad config, an out-of-range option, a missing
file) is one line on stderr and a non-zero exit code, never a traceback.
"""

from __future__ import annotations

import sys
from enum import Enum
from pathlib import Path
from typing import Annotated, Optional

import typer

from piezoctl import __version__
from piezoctl.errors import PiezoctlError

app = typer.Typer(
    name="piezoctl",
    help="Experiment runner for observer-based repetitive-learning control of piezo nanopositioning stages.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # plain one-line usage errors, also in logs and CI
)


class ControllerName(str, Enum):
    """The paper's controllers."""

    emk = "emk"
    observer = "observer"
    proposed = "proposed"


ConfigArg = Annotated[
    Optional[Path],
    typer.Argument(help="Experiment config (YAML). Omitted: the paper's set-up on the built-in virtual stage.",
                   show_default=False),
]
OutOpt = Annotated[
    Optional[Path],
    typer.Option("--out", help="Run folder to create (new or empty). Default: runs/<time>-<config>-..."),
]


def _bounded(name: str, unit: str, lo: float, hi: float):
    """Option callback refusing values outside [lo, hi], naming the value, the limits and the unit."""

    def check(value: float | None) -> float | None:
        if value is not None and not (lo <= value <= hi):
            raise typer.BadParameter(f"{name} = {value:g} {unit} outside {lo:g} {unit} <= {name} <= {hi:g} {unit}")
        return value

    return check


def _version(value: bool) -> None:
    if value:
        typer.echo(f"piezoctl {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    """piezoctl: identify, calibrate and control a piezo stage (virtual by default)."""


def _fail(exc: PiezoctlError) -> None:
    for line in str(exc).splitlines() or [type(exc).__name__]:
        typer.echo(f"error: {line}", err=True)
    raise typer.Exit(code=exc.exit_code)


def _load(config: Path | None):
    from piezoctl.config import Config, default_gains, dump_config, load_config

    cfg = Config(gains=default_gains()) if config is None else load_config(config)
    return cfg, dump_config(cfg)


def _radius(r: float) -> str:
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
    head = (f"{g.controller}: {word}, spectral radius {_radius(g.spectral_radius)} (margin {g.margin:.3g}) "
            f"on the nominal model, {_radius(g.spectral_radius_true_plant)} on the stage's plant; ")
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
    reasons = [f"{g.controller} is unstable (spectral radius {_radius(g.spectral_radius)} on the nominal model)"
               for g in report.gains if not g.stable]
    reasons += [f"{g.controller} is unstable on the stage's plant (spectral radius "
                f"{_radius(g.spectral_radius_true_plant)})" for g in report.gains if g.stable and not g.ok]
    reasons += [f"the reference at {e.omega_rad_s:g} rad/s cannot be reached (u leaves the amplifier input "
                f"by {-e.headroom_v:.2f} V)" for e in report.envelope if not e.ok]
    if not reasons:
        n = len(report.gains)
        return (f"ok: {n} gain set{'s' if n != 1 else ''} stable at ΔT = {report.dt_s:g} s "
                f"and the reference fits the amplifier at every ω")
    return "check failed: " + "; ".join(reasons)


@app.command()
def calibrate(
    config: ConfigArg = None,
    out: OutOpt = None,
) -> None:
    """Calibrate the static hysteresis (eq 5-7) with a 1 rad/s open-loop loop; writes hysteresis.h5."""
    from piezoctl.experiment.calibrate import calibrate as run_calibration
    from piezoctl.io.hysteresis_file import save_hysteresis
    from piezoctl.io.rundir import default_run_dir, staged_run_dir

    try:
        cfg, text = _load(config)
        result = run_calibration(cfg)
        folder = out or default_run_dir(cfg.source, "calibrate")
        with staged_run_dir(folder) as tmp:
            (tmp / "config.yaml").write_text(text)
            save_hysteresis(tmp / "hysteresis.h5", result.hysteresis, result.u_loop_v, result.y_loop_v)
    except PiezoctlError as exc:
        _fail(exc)
    h = result.hysteresis
    typer.echo(f"A_in = {h.a_in_v:.4f} V, A_out = {h.a_out_v * 10:.4f} µm ({h.a_out_v:.4f} V), "
               f"|A_out/A_in| = {h.a_out_v / h.a_in_v:.4f} (b/a2 = {cfg.model.static_gain:.4f})")
    typer.echo(f"loop width = {100 * result.loop_width_frac:.1f} % of the output range; "
               f"input {result.u_lo_v:.3f}..{result.u_lo_v + result.u_span_v:.3f} V "
               f"({result.iterations} iterations)")
    typer.echo(f"model (8) vs stage loop: max error {result.model_error_um:.3f} µm")
    typer.echo(f"wrote {folder / 'hysteresis.h5'}")


@app.command()
def simulate(
    config: ConfigArg = None,
    controller: Annotated[ControllerName, typer.Option("--controller", "-c", help="Control law.")] = ControllerName.proposed,
    omega: Annotated[Optional[float], typer.Option(
        "--omega", "-w", callback=_bounded("omega", "rad/s", 1e-3, 1e4),
        help="Reference angular velocity, rad/s (0.001..10000). Default: the config's first.")] = None,
    duration: Annotated[Optional[float], typer.Option(
        "--duration", "-d", callback=_bounded("duration", "s", 1e-3, 3600.0),
        help="Run length, s (0.001..3600). Default: the config's.")] = None,
    hysteresis: Annotated[Optional[Path], typer.Option("--hysteresis", exists=True, dir_okay=False,
                                                       help="hysteresis.h5 from `calibrate`. Default: calibrate (cached).")] = None,
    out: OutOpt = None,
) -> None:
    """Run one closed-loop tracking run on the virtual stage; prints the MAE and writes traces.h5."""
    from piezoctl.experiment.calibrate import load_or_calibrate
    from piezoctl.experiment.check import check_gain_set
    from piezoctl.experiment.output import write_tracking_folder
    from piezoctl.experiment.simulate import run_tracking
    from piezoctl.io.rundir import default_run_dir

    try:
        cfg, text = _load(config)
        gc = check_gain_set(cfg, controller.value)
        if not gc.ok:
            typer.echo(f"warning: {controller.value} is unstable at ΔT = {cfg.dt_s:g} s: spectral radius "
                       f"{_radius(gc.spectral_radius)} on the nominal model, "
                       f"{_radius(gc.spectral_radius_true_plant)} on the stage's plant; "
                       "running anyway (see `piezoctl check`)", err=True)
        w = cfg.reference.omega_rad_s[0] if omega is None else omega
        table, origin = load_or_calibrate(cfg, hysteresis)
        result = run_tracking(cfg, controller.value, w, table, duration)
        folder = out or default_run_dir(cfg.source, controller.value, f"w{w:g}")
        write_tracking_folder(folder, text, [result], kind="simulate", hysteresis=table,
                              extra_attrs={"feedforward": origin})
    except PiezoctlError as exc:
        _fail(exc)
    m = result.metrics
    typer.echo(f"{controller.value} at {w:g} rad/s, {result.attrs['duration_s']:g} s: "
               f"MAE = {m.mae_um:.4f} µm (last period {m.mae_last_period_um:.4f} µm, "
               f"max |e| {m.max_abs_e_um:.3f} µm), u in {m.u_min_v:.2f}..{m.u_max_v:.2f} V")
    typer.echo(f"wrote {folder}")


@app.command()
def check(
    config: ConfigArg = None,
    controller: Annotated[Optional[ControllerName], typer.Option(
        "--controller", "-c", help="Check only this gain set. Default: every gain set of the config.")] = None,
) -> None:
    """Check each gain set's stability at the config's ΔT and the reference against the amplifier; runs nothing."""
    from piezoctl.experiment.check import check_config

    try:
        cfg, _ = _load(config)
        report = check_config(cfg, None if controller is None else [controller.value])
    except PiezoctlError as exc:
        _fail(exc)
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


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
