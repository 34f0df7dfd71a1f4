"""How a session ended, on disk: the honest status and exit code, the timing summary, the trace's close.

A failed shutdown ramp or a dead trace writer is never recorded as
``completed``: exit 3 (the safe value was written directly), 4 (the output
could not be driven safe) and a writer failure each give an ``aborted:``
status that says so, in ``traces.h5`` and on the command line.
"""

from __future__ import annotations

import signal

import numpy as np

from piezoctl.io.stream import H_RAMP_N, TraceStream, mark_status
from piezoctl.sim.tracking import TrackingMetrics


def final_status(report: dict, writer_error: str) -> tuple[str, int]:
    """The honest status and exit code: a failed shutdown or a dead writer is never ``completed``."""
    status = report["status"]
    if writer_error:
        status = f"aborted: trace writer failed ({writer_error}); the loop stopped and ramped the output safe"
    code = 0 if status == "completed" else 1
    if status == "interrupted":
        code = 128 + int(signal.Signals[report["stop_signal"]])
    if report["ramp_failed"]:
        base = "" if status in ("completed", "interrupted") else status.removeprefix("aborted: ") + "; "
        if report.get("unsafe"):
            status, code = f"aborted: {base}OUTPUT NOT SAFE: {report['ramp_failed']}; could not write the safe value", 4
        else:
            status, code = f"aborted: {base}{report['ramp_failed']}; safe value written directly", 3
    return status, code


def timing_summary(stream: TraceStream) -> dict:
    timing = {}
    lat, comp = stream.ds["lateness"][()] * 1e6, stream.ds["compute"][()] * 1e6
    for name, a in (("lateness", lat), ("compute", comp)):
        timing.update({f"{name}_p50": float(np.percentile(a, 50)), f"{name}_p99": float(np.percentile(a, 99)),
                       f"{name}_max": float(a.max())})
    return timing


def close_trace(s, rec, report: dict, status: str,
                 notes: list) -> tuple[dict, TrackingMetrics | None]:
    """Last drain, the ramps, final attributes and the status; every failure becomes a note."""
    stream, ring = rec.stream, rec.ring
    timing, metrics = {}, None
    try:
        ramp = ring.ramp[: int(ring.header[H_RAMP_N])]
        if ramp.size:
            stream.write_extra("ramp_in_u", ramp[ramp[:, 2] == 1, 1], "V", "start-up ramp and settle hold outputs")
            stream.write_extra("ramp_out_u", ramp[ramp[:, 2] == 3, 1], "V", "shutdown ramp outputs")
        if stream.n:
            timing = timing_summary(stream)
            metrics = TrackingMetrics.compute(stream.ds["e"][()], stream.ds["u"][()], s.ref.period_s / s.cfg.dt_s)
        final = {"samples": stream.n, "overruns": report["overruns"], "missed_outputs": report["missed"],
                 "realtime": report["realtime"], "stop_signal": report["stop_signal"], "reason": status,
                 **{f"{k}_us": v for k, v in timing.items()}}
        if metrics is not None:
            final.update({"mae_um": metrics.mae_um, "max_abs_e_um": metrics.max_abs_e_um})
        stream.close(final)
        mark_status(s.out_dir / "traces.h5", status)
    except (OSError, RuntimeError, ValueError, KeyError) as exc:
        notes.append(f"could not record the final status in traces.h5 ({exc}); `piezoctl recover` it")
    return timing, metrics
