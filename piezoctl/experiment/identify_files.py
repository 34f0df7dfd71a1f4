"""Files of an ``identify`` run folder: traces.h5, frf.h5 and model.yaml.

``traces.h5`` (kind ``identify``)::

    /            attrs: piezoctl_version, created_utc, config_yaml, kind = 'identify'
    /identify    attrs: dt_s, source, and the excitation (offset_v, amplitude_v, ...)
    /identify/t  (K,) s, a dimension scale, 0 at the start of the sweep
    /identify/u  (K,) V, amplifier input as applied
    /identify/y  (K,) V, sensor reading (1 V = 10 µm)

``frf.h5`` (read by the report command; a fixed contract)::

    /freq_hz            (F,) Hz
    /h_re, /h_im        (F,) V/V   measured H1, sensor V per amplifier-input V
    /coherence          (F,) 1     γ²
    /fit_re, /fit_im    (F,) V/V   fitted model at freq_hz: its exact ZOH equivalent at ΔT,
                                   with the delay (what sampled data measure)
    /  attrs: a1, a2, b, a1_se, a2_se, b_se, delay_s, order, fit_percent,
              worst_coherence, band_lo_hz, band_hi_hz, device (+ zeros, num, den, ...)

All datasets carry a ``units`` attribute and are written with
:data:`~piezoctl.io.hdf5.DATASET_OPTIONS` (gzip, shuffle, fletcher32), built in
memory and written atomically (:func:`~piezoctl.io.hdf5.h5_writer`).
``model.yaml`` is a model file a config can refer to (``model: model.yaml``).
"""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from piezoctl import __version__
from piezoctl.identify.frf import Recording
from piezoctl.identify.pipeline import Identification
from piezoctl.io.hdf5 import DATASET_OPTIONS, h5_writer
from piezoctl.io.traces import stamp_provenance, write_run_group

_OPTS = DATASET_OPTIONS
_UNITS = {"t": "s", "u": "V", "y": "V"}
_LONG_NAMES = {"t": "time from the start of the sweep", "u": "amplifier input as applied",
               "y": "sensor reading (1 V = 10 um)"}


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _dataset(group, name: str, data, units: str, long_name: str):
    ds = group.create_dataset(name, data=np.asarray(data, dtype=np.float64), **_OPTS)
    ds.attrs["units"] = units
    ds.attrs["long_name"] = long_name
    return ds


def write_identify_traces(path: Path, rec: Recording, *, config_yaml: str, attrs: dict) -> None:
    """Write the recorded sweep as ``traces.h5`` with root kind ``identify``.

    Parameters
    ----------
    path : Path
        New file.
    rec : Recording
    config_yaml : str
        Resolved config, stored as the root attribute ``config_yaml``.
    attrs : dict
        Attributes of ``/identify`` (the excitation and the device).
    """
    with h5_writer(path) as f:
        stamp_provenance(f, config_yaml=config_yaml, kind="identify")
        write_run_group(f, "identify", {"t": rec.t, "u": rec.u, "y": rec.y}, _UNITS,
                        {"dt_s": rec.dt_s, "source": rec.source, **attrs}, long_names=_LONG_NAMES)


def summary(ident: Identification, device: str) -> dict:
    """The numbers of a fit, as stored in frf.h5 attributes and model.yaml."""
    m = ident.fit.model
    return {
        "a1": ident.a1, "a2": ident.a2, "b": ident.b,
        "a1_se": ident.a1_se, "a2_se": ident.a2_se, "b_se": ident.b_se,
        "delay_s": float(m.delay_s), "delay_se_s": ident.fit.delay_se_s,
        "order": int(m.order), "zeros": int(m.zeros),
        "fit_percent": ident.fit_percent, "frf_fit_percent": ident.fit.frf_fit_percent,
        "worst_coherence": ident.worst_coherence,
        "band_lo_hz": float(ident.frf.band_hz[0]), "band_hi_hz": float(ident.frf.band_hz[1]),
        "device": device,
    }


def write_frf(path: Path, ident: Identification, device: str) -> None:
    """Write ``frf.h5``: measured H1, coherence and the fitted model's response (see module doc)."""
    frf = ident.frf
    fit = ident.fit.model.zoh_response(frf.freq_hz, frf.dt_s)
    with h5_writer(path) as f:
        f.attrs["piezoctl_version"] = __version__
        f.attrs["created_utc"] = _now()
        for key, value in summary(ident, device).items():
            f.attrs[key] = value
        f.attrs["num"] = ident.fit.model.num
        f.attrs["den"] = ident.fit.model.den
        f.attrs["num_se"] = ident.fit.num_se
        f.attrs["den_se"] = ident.fit.den_se
        f.attrs["dt_s"] = frf.dt_s
        f.attrs["averages"] = frf.averages
        f.attrs["averages_effective"] = frf.averages_effective
        f.attrs["min_coherence"] = ident.settings.min_coherence
        f.attrs["coherence_gate"] = max(ident.settings.min_coherence, frf.coherence_limit)
        f.attrs["excited_lo_hz"], f.attrs["excited_hi_hz"] = frf.supported_hz
        f.attrs["used"] = ident.fit.used.astype(np.int8)
        f.attrs["refined_time_domain"] = int(ident.refined)
        f.attrs["source"] = ident.recording.source
        fr = _dataset(f, "freq_hz", frf.freq_hz, "Hz", "frequency")
        fr.make_scale("freq_hz")
        for name, data, units, note in (
                ("h_re", frf.h.real, "V/V", "measured H1, real part (sensor V per amplifier-input V)"),
                ("h_im", frf.h.imag, "V/V", "measured H1, imaginary part"),
                ("coherence", frf.coherence, "1", "magnitude-squared coherence"),
                ("fit_re", fit.real, "V/V", "fitted model, ZOH equivalent at dt_s with delay, real part"),
                ("fit_im", fit.imag, "V/V", "fitted model, ZOH equivalent at dt_s with delay, imaginary part")):
            _dataset(f, name, data, units, note).dims[0].attach_scale(fr)


def _num(x: float) -> str:
    return ".nan" if not np.isfinite(x) else f"{x:.6g}"


def model_yaml(ident: Identification, device: str, data: str) -> str:
    """Text of ``model.yaml``: a model file a config may refer to (``model: model.yaml``).

    Parameters
    ----------
    ident : Identification
    device : str
        The device identified (or ``file``).
    data : str
        Where the data came from: ``traces.h5`` of this run, or the file given.
    """
    s = summary(ident, device)
    m = ident.fit.model
    head = [
        "# Identified by piezoctl identify: x'' + a1 x' + a2 x = b u (eq 4), x in sensor V",
        "# (1 V = 10 um), u the amplifier input in V. Refer to it with  model: <this file>",
        f"# natural frequency {ident.natural_frequency_rad_s:.6g} rad/s "
        f"({ident.natural_frequency_rad_s / (2 * np.pi):.4g} Hz), damping {ident.damping:.4g}, "
        f"static gain {ident.static_gain:.6g} V/V",
    ]
    if ident.is_eq4:
        body = [
            f"a1: {_num(s['a1'])}                # damping, 1/s",
            f"a2: {_num(s['a2'])}                # stiffness, 1/s^2",
            f"b: {_num(s['b'])}                 # input gain, sensor V/s^2 per V",
            f"a1_se: {_num(s['a1_se'])}          # standard errors, sigma^2 (J'J)^-1 of the "
            + ("time-domain output error" if ident.refined else "frequency-domain fit"),
            f"a2_se: {_num(s['a2_se'])}",
            f"b_se: {_num(s['b_se'])}",
        ]
    else:
        body = [
            "# not eq 4: the controllers cannot use this model (identify with --order 2 --zeros 0)",
            f"num: [{', '.join(_num(v) for v in m.num)}]   # numerator, highest power first",
            f"den: [{', '.join(_num(v) for v in m.den)}]   # denominator, highest power first",
            f"num_se: [{', '.join(_num(v) for v in ident.fit.num_se)}]",
            f"den_se: [{', '.join(_num(v) for v in ident.fit.den_se)}]",
        ]
    body += [
        f"delay_s: {_num(s['delay_s'])}           # input delay, s (informational: the controllers ignore it)",
        f"delay_se_s: {_num(s['delay_se_s'])}",
        f"order: {s['order']}                  # poles",
        f"zeros: {s['zeros']}",
        f"fit_percent: {s['fit_percent']:.4g}        # time-domain NRMSE fit, %",
        f"frf_fit_percent: {s['frf_fit_percent']:.4g}",
        f"worst_coherence: {_num(s['worst_coherence'])}",
        f"band_hz: [{s['band_lo_hz']:g}, {s['band_hi_hz']:g}]",
        f"dt_s: {ident.recording.dt_s:g}",
        f"data: {_quote(data)}",
        f"device: {_quote(device)}",
        f"identified_utc: {_quote(_now())}",
        f"piezoctl_version: {_quote(__version__)}",
    ]
    return "\n".join(head + body) + "\n"


def _quote(text: str) -> str:
    return "'" + str(text).replace("'", "''") + "'"
