"""`piezoctl check`: stability margins, drift rejection and the amplifier envelope, against closed forms."""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np
import pytest
from conftest import PAPER, ROOT
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.config import load_config
from piezoctl.controllers.analysis import per_sample_matrix, steady_drift_error_v
from piezoctl.experiment.check import check_config, check_envelope, reference_input_v
from piezoctl.models.plant import zoh_discretize

LITERAL = ROOT / "configs" / "paper-literal-kp.yaml"
runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def gain_lines(output: str) -> dict[str, str]:
    return {m.group(1): m.group(0) for m in re.finditer(r"^(emk|observer|proposed): .*$", output, re.M)}


# --- the library ---------------------------------------------------------------------------------

def test_paper_gain_sets_are_stable(paper_cfg):
    rep = check_config(paper_cfg)
    assert [g.controller for g in rep.gains] == ["emk", "observer", "proposed"]
    for g in rep.gains:
        assert 0.98 < g.spectral_radius < 1.0 and 0.98 < g.spectral_radius_true_plant < 1.0
        assert g.stable and g.ok and g.margin == pytest.approx(1.0 - g.spectral_radius)
    assert rep.gains[2].spectral_radius == pytest.approx(0.9898, abs=1e-4)
    assert rep.ok


def test_literal_kp_is_unstable():
    cfg = load_config(LITERAL)
    rep = check_config(cfg)
    g = {c.controller: c for c in rep.gains}
    # Measured on eq 60's set-up: 5.318 on the nominal model (a1 = 650), 5.221 on the stage (a1 = 1650).
    assert g["proposed"].spectral_radius == pytest.approx(5.318, abs=0.001)
    assert g["proposed"].spectral_radius_true_plant == pytest.approx(5.221, abs=0.001)
    assert not g["proposed"].stable and g["proposed"].margin < -4
    assert math.isnan(g["proposed"].steady_drift_error_um)  # no steady state
    assert g["emk"].stable and g["observer"].stable
    assert not rep.ok
    # The literal config is the paper's with only the learning law changed.
    paper = load_config(PAPER)
    assert cfg.gains["proposed"] == dataclasses.replace(paper.gains["proposed"], learning_law="literal",
                                                        source=cfg.gains["proposed"].source)
    assert cfg.stage == paper.stage and cfg.reference == paper.reference and cfg.model == paper.model


def test_emk_steady_drift_error_matches_continuous_closed_form(paper_cfg):
    # Continuous time: r' = -λ r + d, so r_ss = d/λ and e_ss = r_ss/α.
    d = paper_cfg.stage.drift.offset
    g = paper_cfg.gains["emk"]
    closed_form_um = d / (g.lam * g.alpha) * 10.0
    assert closed_form_um == pytest.approx(2.69, abs=0.01)
    e_um = steady_drift_error_v(g, paper_cfg.model, paper_cfg.dt_s, d) * 10.0
    assert e_um == pytest.approx(closed_form_um, rel=0.02)
    rep = check_config(paper_cfg)
    assert rep.gains[0].steady_drift_error_um == pytest.approx(closed_form_um, rel=0.02)
    for c in rep.gains[1:]:  # the observer integrates the drift away
        assert abs(c.steady_drift_error_um) < 1e-6


def test_steady_state_is_a_fixed_point_of_the_simulated_loop(paper_cfg):
    # Independent of the solve: iterate the probed loop from rest and watch it settle.
    g, m, dt, d = paper_cfg.gains["observer"], paper_cfg.model, paper_cfg.dt_s, 1e5
    big_m = per_sample_matrix(g, m, dt)
    zoh = zoh_discretize(m.a1, m.a2, dt)
    gd = np.array([zoh.gamma[0] * d, zoh.gamma[1] * d, 0.0, 0.0])
    v = np.zeros(4)
    for _ in range(20000):
        v = big_m @ v + gd
    assert abs(v[0]) < 1e-9
    assert steady_drift_error_v(g, m, dt, d) == pytest.approx(v[0], abs=1e-9)
    g = paper_cfg.gains["emk"]
    big_m = per_sample_matrix(g, m, dt)
    v = np.zeros(3)
    for _ in range(20000):
        v = big_m @ v + gd[:3]
    assert steady_drift_error_v(g, m, dt, d) == pytest.approx(v[0], rel=1e-6)


@pytest.mark.parametrize("omega", [10.0, 30.0, 50.0, 500.0])
def test_envelope_matches_closed_form(paper_cfg, omega):
    # x_d = c + A(1 - cos ωt): u = [a2(c+A) - d0]/b + (A/b)[(ω² - a2) cos ωt + a1 ω sin ωt].
    m, d0 = paper_cfg.model, paper_cfg.stage.drift.offset
    half = paper_cfg.reference.trip_um / 20.0  # V
    mid = (m.a2 * (paper_cfg.reference.offset_um / 10.0 + half) - d0) / m.b
    amp = half / m.b * math.hypot(omega**2 - m.a2, m.a1 * omega)
    e = check_envelope(paper_cfg, omega)
    assert e.u_min_v == pytest.approx(mid - amp, abs=1e-4) and e.u_max_v == pytest.approx(mid + amp, abs=1e-4)
    assert e.headroom_v == pytest.approx(min(e.u_min_v + 2.0, 12.0 - e.u_max_v))
    t, u = reference_input_v(paper_cfg, omega)
    assert t[-1] >= 2 * math.pi / omega  # a whole period


def test_paper_reference_fits_the_amplifier(paper_cfg):
    rep = check_config(paper_cfg)
    assert [e.omega_rad_s for e in rep.envelope] == [10.0, 30.0, 50.0]
    for e in rep.envelope:
        assert e.ok and e.headroom_v > 1.5 and -2.0 < e.u_min_v < e.u_max_v < 12.0


# --- the command ---------------------------------------------------------------------------------

def test_check_paper_config_all_stable():
    r = invoke("check", PAPER)
    assert r.exit_code == 0, r.output
    lines = gain_lines(r.output)
    assert set(lines) == {"emk", "observer", "proposed"}
    for name, line in lines.items():
        assert re.match(rf"{name}: STABLE, spectral radius 0\.9[89]\d\d \(margin 0\.0", line)
        assert "on the nominal model" in line and "on the stage's plant" in line
    assert "0.9898 (margin 0.0102)" in lines["proposed"]
    assert re.search(r"drift 2\.69\d µm", lines["emk"])
    assert lines["observer"].endswith("drift 0.000 µm") and lines["proposed"].endswith("drift 0.000 µm")
    for w in (10, 30, 50):
        assert re.search(rf"^reference at {w} rad/s needs u in .*: fits .*headroom 1\.\d\d V$", r.output, re.M)
    assert "without the hysteresis feedforward" in r.output
    assert r.output.strip().splitlines()[-1].startswith("ok:")


def test_check_literal_config_fails():
    r = invoke("check", LITERAL)
    assert r.exit_code == 1
    lines = gain_lines(r.output)
    assert lines["proposed"].startswith("proposed: UNSTABLE, spectral radius 5.318")
    assert lines["emk"].startswith("emk: STABLE") and lines["observer"].startswith("observer: STABLE")
    last = r.output.strip().splitlines()[-1]
    assert "proposed" in last and "unstable" in last and "5.318" in last
    assert "Traceback" not in r.output


def test_check_controller_restricts_output():
    r = invoke("check", LITERAL, "--controller", "observer")
    assert r.exit_code == 0, r.output
    assert set(gain_lines(r.output)) == {"observer"}
    r = invoke("check", LITERAL, "-c", "proposed")
    assert r.exit_code == 1 and set(gain_lines(r.output)) == {"proposed"}


def test_check_without_config_is_the_paper():
    r = invoke("check")
    assert r.exit_code == 0, r.output
    assert set(gain_lines(r.output)) == {"emk", "observer", "proposed"}


def test_check_unreachable_reference(tmp_path):
    # At 1100 rad/s the nominal inverse needs mid ± amp with (closed form, as above)
    # amp = (A/b)·hypot(ω² − a2, a1 ω) ≈ 8.1 V around ≈ 4.0 V: beyond -2..12 V; 10 rad/s still fits.
    cfg = tmp_path / "fast.yaml"
    cfg.write_text("reference: {omega_rad_s: [10, 1100]}\n")
    m = load_config(cfg).model
    w, half = 1100.0, 4.5
    mid = (m.a2 * half - 1e5) / m.b
    amp = half / m.b * math.hypot(w**2 - m.a2, m.a1 * w)
    headroom = min(mid - amp + 2.0, 12.0 - mid - amp)
    assert headroom < -1.0
    r = invoke("check", cfg)
    assert r.exit_code == 1
    assert re.search(r"^reference at 10 rad/s .*: fits", r.output, re.M)
    line = re.search(r"^reference at 1100 rad/s .*$", r.output, re.M).group(0)
    assert "does NOT fit" in line and f"headroom {headroom:.2f} V" in line
    assert set(gain_lines(r.output)) == {"emk", "observer", "proposed"}
    assert all("STABLE," in v for v in gain_lines(r.output).values())
    last = r.output.strip().splitlines()[-1]
    assert "1100 rad/s" in last and "cannot be reached" in last


def test_check_missing_config_is_one_line(tmp_path):
    r = invoke("check", tmp_path / "nope.yaml")
    assert r.exit_code == 2
    assert len(r.output.strip().splitlines()) == 1
    assert "nope.yaml" in r.output and "Traceback" not in r.output


def test_check_controller_without_gain_set(tmp_path):
    # A config may hold only some gain sets.
    cfg = tmp_path / "only-emk.yaml"
    cfg.write_text("gains:\n  emk: {lambda: 90, alpha: 4130}\n")
    assert list(load_config(cfg).gains) == ["emk"]
    r = invoke("check", cfg, "-c", "proposed")
    assert r.exit_code == 2 and "proposed" in r.output and len(r.output.strip().splitlines()) == 1


def test_simulate_warns_on_unstable_gain_set(tmp_path):
    r = invoke("simulate", LITERAL, "-c", "proposed", "-w", 10, "-d", 0.2, "--out", tmp_path / "lit", "--no-report")
    warnings = [ln for ln in r.output.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1
    assert "proposed" in warnings[0] and "unstable" in warnings[0] and "5.318" in warnings[0]
    assert r.exit_code == 0, r.output  # it still runs: only a later `track` refuses
    assert (tmp_path / "lit" / "traces.h5").exists()


def test_simulate_does_not_warn_on_stable_gain_sets(tmp_path):
    for c in ("proposed", "emk"):
        r = invoke("simulate", PAPER, "-c", c, "-w", 10, "-d", 0.2, "--out", tmp_path / c, "--no-report")
        assert r.exit_code == 0, r.output
        assert "warning" not in r.output
    # The literal config's stable sets do not warn either.
    r = invoke("simulate", LITERAL, "-c", "observer", "-w", 10, "-d", 0.2, "--out", tmp_path / "obs", "--no-report")
    assert r.exit_code == 0 and "warning" not in r.output


def test_check_help():
    r = invoke("check", "--help")
    assert r.exit_code == 0 and "Usage" in r.output and "--controller" in r.output


def test_stable_on_nominal_but_not_on_the_stage_plant(tmp_path):
    # A stage with 9x the nominal b: the nominal loop is fine, the stage's is not; that fails the check too.
    cfg = tmp_path / "stiff.yaml"
    cfg.write_text("stage:\n  model: {a1: 650, a2: 5.19e5, b: 5.0e6}\n")
    rep = check_config(load_config(cfg), ["proposed"])
    g = rep.gains[0]
    assert g.stable and not g.stable_true_plant and not g.ok and not rep.ok
    assert g.spectral_radius_true_plant == pytest.approx(1.368, abs=0.001)  # measured (nominal a1 = 650)
    r = invoke("check", cfg, "-c", "proposed")
    assert r.exit_code == 1
    assert "proposed: STABLE on the nominal model but UNSTABLE on the stage's plant" in r.output
    assert "no steady state" in r.output and "stage's plant" in r.output.strip().splitlines()[-1]


def test_q_filter_does_not_change_the_check(tmp_path):
    # The per-sample loop holds the memory, so a Q-filter leaves it alone; a filter reaching
    # further back than 1 s (valid at 2 rad/s, T = 3.14 s) must not be refused by the probe.
    cfg = tmp_path / "q.yaml"
    cfg.write_text("reference: {omega_rad_s: [2]}\ngains:\n"
                   "  proposed: {lambda: 90, alpha: 4130, k1: 530, kp: 6000, kq: 19, q_filter_hz: 0.5}\n")
    q = check_config(load_config(cfg)).gains[0]
    plain = check_config(load_config(PAPER), ["proposed"]).gains[0]
    assert q.spectral_radius == pytest.approx(plain.spectral_radius, rel=1e-12)
    assert invoke("check", cfg).exit_code == 0


# --- the learning memory, period to period (issue 14 item 4) --------------------------------------

WHOLE_W = 2 * math.pi / (1250 * 1e-4)  # 50.265 rad/s: T = 1250 ΔT exactly


def linear_stage(cfg):
    """The config's stage without hysteresis, drift, noise, converters or clamps: the linear loop."""
    s = cfg.stage
    return dataclasses.replace(
        s, noise_v=0.0, adc_bits=0, dac_bits=0, amplifier_input_v=(-1e9, 1e9), adc_range_v=(-1e9, 1e9),
        dac_range_v=(-1e9, 1e9), drift=dataclasses.replace(s.drift, offset=0.0, amplitude=0.0),
        hysteresis=dataclasses.replace(s.hysteresis, loop_width_frac=0.0))


def test_per_period_growth_matches_a_long_simulation(paper_cfg):
    # Independent of the z-domain formula: run the real fused loop (kernel and stage) for
    # 800 periods from a seeded first period and watch each harmonic of the memory f̂.
    from piezoctl.controllers import make_controller
    from piezoctl.controllers.analysis import period_growth
    from piezoctl.controllers.law import PARTS
    from piezoctl.models.stage import VirtualStage, build_stage_physics
    from piezoctl.sim.loop import closed_loop

    n_per, periods, dt = 1250, 800, paper_cfg.dt_s
    stage_cfg = linear_stage(paper_cfg)
    phys = build_stage_physics(stage_cfg, dt)
    assert phys.hysteresis.w0 == 1.0
    stage = VirtualStage(phys)
    g = paper_cfg.gains["proposed"]
    ctrl = make_controller(g, paper_cfg.model, dt, n_per * dt, None, (-1e9, 1e9))
    n = periods * n_per
    zero = np.zeros(n)
    noise = np.zeros(n)
    noise[:n_per] = np.random.default_rng(1).standard_normal(n_per) * 1e-3  # the seed
    x, u, ua, xt = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    parts = np.zeros((len(PARTS), n))
    h = phys.hysteresis
    done = closed_loop(ctrl.kernel_id, stage.params, h.weights, h.thresholds_v, stage.xv, stage.play, noise,
                       ctrl.params, ctrl.state, ctrl.memory, ctrl.table, zero, zero, zero, zero,
                       x, u, ua, parts, xt)
    assert done == n
    spectrum = np.abs(np.fft.rfft(parts[PARTS.index("f_hat")].reshape(periods, n_per), axis=1))
    j1, j2 = 300, periods - 1
    measured = (spectrum[j2] / spectrum[j1]) ** (1.0 / (j2 - j1))
    # The analysis on the harmonics of 1/T: θ_m = 2π m / N for m = 0..N/2.
    pg = period_growth(g, paper_cfg.model, dt, n_per * dt, stage_cfg.model, q_filter_hz=0.0,
                       points=n_per // 2 + 1)
    m_star = int(np.argmax(pg.growth))
    assert pg.divergent and pg.peak == pytest.approx(1.0013, abs=1e-4)
    assert pg.freq_hz[m_star] == pytest.approx(m_star / (n_per * dt))
    assert int(np.argmax(measured)) == m_star  # the fastest-growing harmonic is the predicted one
    assert measured[m_star] == pytest.approx(pg.growth[m_star], abs=2e-7)
    # Growing harmonics around it agree as well.
    for m in (100, m_star - 20, m_star + 20):
        assert measured[m] == pytest.approx(pg.growth[m], abs=1e-5), m


def test_check_flags_whole_sample_period_and_the_q_filter_clears_it(tmp_path):
    plain = tmp_path / "whole.yaml"
    plain.write_text(f"reference: {{omega_rad_s: [50, {WHOLE_W!r}]}}\n")
    rep = check_config(load_config(plain), ["proposed"])
    assert rep.gains[0].ok  # stable per sample ...
    frac, whole = rep.learning
    assert not frac.divergent and frac.growth < 1.0 and not frac.whole_sample_period
    assert whole.divergent and whole.whole_sample_period  # ... but not per period
    assert whole.growth == pytest.approx(1.0015, abs=1e-4) and 1000 < whole.growth_hz < 2000
    assert whole.other_q_filter_hz == 500.0 and whole.other_growth < 1.0
    assert not rep.ok
    r = invoke("check", plain, "-c", "proposed")
    assert r.exit_code == 1
    line = next(ln for ln in r.output.splitlines() if "50.2655 rad/s (T = 1250.00 ΔT" in ln)
    assert "a whole number of samples" in line
    assert "STABLE per sample but SLOWLY DIVERGENT per period" in line and "q_filter_hz: 500 fixes it" in line
    assert "q_filter_hz: 500 in the gain set stops it" in r.output.strip().splitlines()[-1]
    # With the Q-filter in the gain set the same case is clean.
    q = tmp_path / "q.yaml"
    q.write_text(f"reference: {{omega_rad_s: [{WHOLE_W!r}]}}\ngains:\n"
                 "  proposed: {lambda: 90, alpha: 4130, k1: 530, kp: 6000, kq: 19, q_filter_hz: 500}\n")
    rep = check_config(load_config(q))
    assert rep.ok and not rep.learning[0].divergent and rep.learning[0].other_growth > 1.0
    r = invoke("check", q)
    assert r.exit_code == 0 and "decays every period with q_filter_hz = 500" in r.output


def test_simulate_warns_on_a_slowly_divergent_memory(tmp_path):
    r = invoke("simulate", "-c", "proposed", "-w", WHOLE_W, "-d", 0.2, "--out", tmp_path / "w", "--no-report")
    assert r.exit_code == 0, r.output
    warnings = [ln for ln in r.output.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and "learning memory grows" in warnings[0] and "q_filter_hz: 500" in warnings[0]


def test_reversed_mismatch_reproduces_the_reviews_figures():
    # The review that filed issue 14 derived, in a separate implementation, on the reversed
    # reading (nominal a1 = 1650, stage a1 = 650): memory growth 0.16 % per period at about
    # 1.2 kHz for the whole-sample period, and a literal-form bound kp·kq ≈ 13 000 on the
    # nominal model against 11 800 on the stage's plant.
    from piezoctl.experiment.check import check_learning

    cfg = load_config(ROOT / "configs" / "paper-reversed-mismatch.yaml")
    cfg = dataclasses.replace(cfg, reference=dataclasses.replace(cfg.reference, omega_rad_s=(WHOLE_W,)))
    c = check_learning(cfg, "proposed", WHOLE_W)
    assert c.growth == pytest.approx(1.0016, abs=1e-4) and c.growth_hz == pytest.approx(1200, rel=0.05)
    g = check_config(cfg, ["proposed"]).gains[0]
    assert g.kpkq_bound[0] == pytest.approx(13000, rel=0.01)
    assert g.kpkq_bound[1] == pytest.approx(11800, rel=0.01)


def test_literal_bound_brackets_the_spectral_radius(paper_cfg):
    # Just below the bound the per-sample loop is stable, just above it is not; on each plant.
    from piezoctl.controllers.analysis import literal_gain_bound, spectral_radius
    from piezoctl.experiment.check import small_signal_plant

    g = dataclasses.replace(paper_cfg.gains["proposed"], learning_law="literal")
    for plant in (None, paper_cfg.stage.model, small_signal_plant(paper_cfg)):
        bound = literal_gain_bound(g, paper_cfg.model, paper_cfg.dt_s, plant)
        below = dataclasses.replace(g, kp=0.995 * bound / g.kq)
        above = dataclasses.replace(g, kp=1.005 * bound / g.kq)
        assert spectral_radius(below, paper_cfg.model, paper_cfg.dt_s, plant) < 1.0
        assert spectral_radius(above, paper_cfg.model, paper_cfg.dt_s, plant) > 1.0
    assert small_signal_plant(paper_cfg).b == pytest.approx(paper_cfg.stage.model.b * 0.7577, rel=1e-4)
