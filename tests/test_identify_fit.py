"""The estimator against independent truth: scipy's ZOH, analytic models, synthetic data."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from piezoctl.config.schema import IdentificationConfig
from piezoctl.experiment.identify import chirp_phase
from piezoctl.identify.fit import fit_model
from piezoctl.identify.frf import Recording, estimate_frf
from piezoctl.identify.model import IdentifyError, TransferModel, fit_percent
from piezoctl.identify.pipeline import identify_recording

DT = 1e-4


def chirp(duration_s=20.0, band=(1.0, 2000.0), amp=0.1):
    t = np.arange(int(round(duration_s / DT))) * DT
    return amp * np.sin(chirp_phase(t, band[0], band[1], duration_s))


def scipy_response(num, den, u, delay_samples=0):
    """y_k for a ZOH input through G, by scipy (y_k read before u_k acts)."""
    sysd = signal.cont2discrete(signal.tf2ss(num, den), DT, method="zoh")
    u_del = np.concatenate([np.zeros(delay_samples), u[:u.size - delay_samples]])
    _, y, _ = signal.dlsim(sysd, u_del)
    return y[:, 0]


def test_chirp_phase_is_logarithmic():
    t = np.linspace(0, 10, 100001)
    f_inst = np.gradient(chirp_phase(t, 2.0, 200.0, 10.0), t) / (2 * np.pi)
    np.testing.assert_allclose(f_inst[[0, 50000, -1]], [2.0, 20.0, 200.0], rtol=1e-3)


@pytest.mark.parametrize("num, den", [
    ([5.53e5], [1.0, 650.0, 5.19e5]),
    ([2.0, 3e3, 4e6], [1.0, 80.0, 3e6, 5e7, 4e12]),
])
def test_zoh_model_matches_scipy(num, den):
    rng = np.random.default_rng(3)
    u = rng.uniform(-1, 1, 3000)
    model = TransferModel(np.array(num), np.array(den))
    np.testing.assert_allclose(model.simulate(u, DT), scipy_response(num, den, u), rtol=1e-7, atol=1e-9)
    # Its frequency response is that of scipy's discrete system.
    f = np.array([1.0, 100.0, 1000.0, 4000.0])
    b, a = signal.cont2discrete((num, den), DT, method="zoh")[:2]
    _, h = signal.freqz(b.ravel(), a, worN=f, fs=1 / DT)
    np.testing.assert_allclose(model.zoh_response(f, DT), h, rtol=1e-5)  # scipy goes through tf form


def test_fractional_delay_is_exact():
    # Oversample 20x: ZOH at DT/20 is exact for the held input, and a delay of
    # 2.35 DT is then 47 fine samples.
    num, den = [5.53e5], [1.0, 650.0, 5.19e5]
    u = np.random.default_rng(4).uniform(-1, 1, 400)
    fine = 20
    sysd = signal.cont2discrete(signal.tf2ss(num, den), DT / fine, method="zoh")
    u_fine = np.concatenate([np.zeros(47), np.repeat(u, fine)])[: u.size * fine]
    _, y_fine, _ = signal.dlsim(sysd, u_fine)
    model = TransferModel(np.array(num), np.array(den), delay_s=2.35 * DT)
    np.testing.assert_allclose(model.simulate(u, DT), y_fine[::fine, 0], atol=1e-10)


def test_fit_percent_is_matlab_nrmse():
    y = np.array([0.0, 1.0, 2.0, 3.0])
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, np.full(4, y.mean())) == pytest.approx(0.0)


def test_h1_of_noise_free_data_is_the_zoh_response():
    num, den = [5.53e5], [1.0, 650.0, 5.19e5]
    u = chirp(10.0, (2.0, 2000.0))
    rec = Recording(u, scipy_response(num, den, u), DT)
    frf = estimate_frf(rec, (5.0, 1000.0))
    truth = TransferModel(np.array(num), np.array(den)).zoh_response(frf.freq_hz, DT)
    err = np.abs(frf.h / truth - 1)
    # A chirp is not stationary: segment leakage leaves ~0.1 % in H1.
    assert np.median(err) < 2e-3 and np.max(err) < 0.02 and frf.worst_coherence > 0.99


def test_two_resonances_with_zeros_and_delay():
    # A stage with two modes and an anti-resonance, delayed by 3 samples, 0.3 mV noise.
    w1, z1, w2, z2, wz, zz = 2 * np.pi * 150, 0.1, 2 * np.pi * 900, 0.05, 2 * np.pi * 600, 0.08
    k = w1**2 * w2**2 / wz**2
    num = k * np.array([1.0, 2 * zz * wz, wz**2])
    den = np.polymul([1.0, 2 * z1 * w1, w1**2], [1.0, 2 * z2 * w2, w2**2])
    u = 4.0 + chirp(20.0, (5.0, 2000.0))
    y = scipy_response(num, den, u - 4.0, delay_samples=3) + np.random.default_rng(5).normal(0, 3e-4, u.size)
    rec = Recording(u, y, DT, "synthetic")
    s = IdentificationConfig(band_hz=(5.0, 2000.0), order=4, zeros=2, fit_delay=True)
    ident = identify_recording(rec, s)
    model = ident.fit.model
    assert model.delay_s == pytest.approx(3 * DT, rel=0.02)
    (fw1, fz1), (fw2, fz2) = model.resonances()
    assert fw1 == pytest.approx(w1, rel=0.01) and fz1 == pytest.approx(z1, rel=0.01)
    assert fw2 == pytest.approx(w2, rel=0.01) and fz2 == pytest.approx(z2, rel=0.01)
    np.testing.assert_allclose(model.den, den, rtol=0.02)
    np.testing.assert_allclose(model.num, num, rtol=0.02)
    assert model.static_gain == pytest.approx(1.0, rel=0.01)
    assert ident.fit_percent > 90
    # The second-order model cannot describe it: a visibly worse fit.
    second = identify_recording(rec, IdentificationConfig(band_hz=(5.0, 2000.0), order=2))
    assert second.fit_percent < ident.fit_percent - 10


def test_standard_errors_cover_the_truth_on_noisy_data():
    a1, a2, b = 650.0, 5.19e5, 5.53e5
    u = chirp(20.0)
    y = scipy_response([b], [1.0, a1, a2], u) + np.random.default_rng(6).normal(0, 1e-3, u.size)
    fit = fit_model(estimate_frf(Recording(u, y, DT), (1.0, 2000.0)))
    got = [fit.model.den[1], fit.model.den[2], fit.model.num[0]]
    se = [fit.den_se[1], fit.den_se[2], fit.num_se[0]]
    for g, s, truth in zip(got, se, (a1, a2, b), strict=False):
        assert 0 < s < 2e-3 * truth
        assert abs(g - truth) < 6 * s + 1e-4 * truth


@pytest.mark.parametrize("make, needle", [
    (lambda u, y: (u[:3000], y[:3000]), "needed: >= 4 averages"),
    (lambda u, y: (u, np.where(np.arange(u.size) == 500, np.nan, y)), "non-finite"),
    (lambda u, y: (u, np.random.default_rng(0).normal(0, 1, u.size)), "coherence"),
    (lambda u, y: (np.full(u.size, 2.0), y), "constant"),
])
def test_bad_data_is_refused_with_what_is_needed(make, needle):
    u = chirp(10.0, (2.0, 2000.0))
    y = scipy_response([5.53e5], [1.0, 650.0, 5.19e5], u)
    uu, yy = make(u, y)
    with pytest.raises(IdentifyError, match=needle) as info:
        identify_recording(Recording(uu, yy, DT, "rec"), IdentificationConfig(band_hz=(2.0, 2000.0)))
    assert "needed" in str(info.value) and "\n" not in str(info.value)
