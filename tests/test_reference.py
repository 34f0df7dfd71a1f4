"""Reference shapes: analytic derivatives against numerical ones, spans, files."""

from __future__ import annotations

import dataclasses

import h5py
import numpy as np
import pytest

from piezoctl.config import load_config_text
from piezoctl.errors import ConfigError, DataError
from piezoctl.experiment.calibrate import calibrate
from piezoctl.reference import PeriodicReference, file_shape, sine_shape, triangle_shape
from piezoctl.sim.tracking import run_tracking

TH = np.linspace(0.0, 4 * np.pi, 400_001)


def numeric_derivatives(shape):
    s, ds, dds = shape(TH)
    h = TH[1] - TH[0]
    return s, ds, dds, np.gradient(s, h), np.gradient(ds, h)


@pytest.mark.parametrize("shape", [sine_shape, triangle_shape(0.05), triangle_shape(0.5), triangle_shape(1.0)])
def test_derivatives_match_finite_differences(shape):
    s, ds, dds, ds_num, dds_num = numeric_derivatives(shape)
    assert s.min() == pytest.approx(0.0, abs=1e-9) and s.max() == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(ds[1:-1], ds_num[1:-1], atol=1e-3)
    # Away from the triangle's acceleration steps (and the ends), d²s must match.
    jump = np.flatnonzero(np.abs(np.diff(dds)) > 1e-6 * np.abs(dds).max())
    keep = np.ones(TH.size, bool)
    keep[[0, -1]] = False
    for j in jump:
        keep[max(j - 2, 0): j + 3] = False
    np.testing.assert_allclose(dds[keep], dds_num[keep], atol=1e-3 * np.abs(dds).max())


def test_triangle_is_linear_between_turnarounds():
    frac = 0.1
    s, ds, dds = triangle_shape(frac)(TH)
    w = frac * np.pi
    ramp = (w / 2 < TH) & (np.pi - w / 2 > TH)
    slope = 1.0 / (np.pi - w / 2)
    np.testing.assert_allclose(ds[ramp], slope)
    np.testing.assert_allclose(dds[ramp], 0.0)
    # The time spent in turnarounds is the configured fraction of the period.
    one = 2 * np.pi > TH
    assert np.mean(dds[one] != 0.0) == pytest.approx(frac, abs=1e-3)


def test_file_shape_reproduces_a_sine(tmp_path):
    n = 256
    theta = np.arange(n) * 2 * np.pi / n
    x_um = 10.0 + 45.0 * (1 - np.cos(theta))
    csv = tmp_path / "period.csv"
    np.savetxt(csv, x_um, header="x_um", comments="", delimiter=",")
    h5 = tmp_path / "period.h5"
    with h5py.File(h5, "w") as f:
        f["x_um"] = x_um
    for path in (csv, h5):
        s, ds, dds = file_shape(path)(TH)
        ref = sine_shape(TH)
        np.testing.assert_allclose(s, ref[0], atol=1e-6)
        np.testing.assert_allclose(ds, ref[1], atol=1e-5)
        np.testing.assert_allclose(dds, ref[2], atol=1e-3)


def test_bad_reference_files(tmp_path):
    short = tmp_path / "short.csv"
    np.savetxt(short, [1.0, 2.0], header="x_um", comments="", delimiter=",")
    with pytest.raises(DataError, match="at least 8"):
        file_shape(short)
    two = tmp_path / "two.csv"
    np.savetxt(two, np.ones((10, 2)), header="a,b", comments="", delimiter=",")
    with pytest.raises(DataError, match="x_um"):
        file_shape(two)


def test_config_refers_to_a_reference_file(tmp_path):
    np.savetxt(tmp_path / "p.csv", 45 * (1 - np.cos(np.arange(64) * 2 * np.pi / 64)),
               header="x_um", comments="", delimiter=",")
    cfg = load_config_text("reference: {shape: file, file: p.csv}\n", base_dir=tmp_path)
    assert cfg.reference.file == str((tmp_path / "p.csv").resolve())
    with pytest.raises(ConfigError, match=r"reference.file.*missing file"):
        load_config_text("reference: {shape: file, file: nope.csv}\n", base_dir=tmp_path)
    with pytest.raises(ConfigError, match=r"smoothing_frac"):
        load_config_text("reference: {shape: triangle, smoothing_frac: 0}\n")


def test_calibration_and_tracking_follow_the_triangle(paper_cfg):
    ref = dataclasses.replace(paper_cfg.reference, shape="triangle", smoothing_frac=0.1)
    cfg = dataclasses.replace(paper_cfg, reference=ref)
    cal = calibrate(cfg)
    # The calibration input has the reference's own shape: a triangle, not a sine.
    u = cal.u_loop_v
    th = np.arange(u.size) * 2 * np.pi / u.size
    expected = cal.u_lo_v + cal.u_span_v * triangle_shape(0.1)(th)[0]
    np.testing.assert_allclose(u, expected, atol=1e-12)
    assert cal.model_error_um < 0.3
    # A 10 Hz-class raster rate (62.8 rad/s = 10 Hz) the stage can follow.
    r = run_tracking(cfg, "proposed", 62.83, cal.hysteresis, duration_s=2.0)
    sine = PeriodicReference.from_config(ref, 62.83).sample(10, 1e-4)
    assert np.isfinite(r.metrics.mae_um) and sine.x_d[0] == 0.0
    assert r.metrics.mae_last_period_um < 0.5
