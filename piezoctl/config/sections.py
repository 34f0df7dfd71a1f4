"""Readers of the config sections that serve one command each: device, compare, identification.

Split from :mod:`piezoctl.config.loader` (which reads the paper's model,
gains, reference, stage and calibration and assembles the
:class:`~piezoctl.config.schema.Config`); each function takes the checked
:class:`~piezoctl.config.reader.Section` (or None when absent) and returns
its dataclass, reporting problems through the section's reader.
"""

from __future__ import annotations

import yaml

from piezoctl.config.reader import ANY, NO_VALUE, NON_NEGATIVE, POSITIVE, Interval, Section
from piezoctl.config.schema import CONTROLLERS
from piezoctl.config.yamlio import line_of

DEVICE_KEYS = ("ai_subdevice", "ai_channel", "ai_range", "ai_range_v", "ai_bits",
               "ao_subdevice", "ao_channel", "ao_range", "ao_range_v", "ao_bits", "aref",
               "sensor_um_per_v", "sensor_offset_v", "amplifier_gain", "amplifier_input_v",
               "amplifier_output_v", "envelope_v", "safe_v", "slew_v_per_s", "ramp_v_per_s",
               "settle_s", "travel_margin_um", "following_error_um", "following_error_s",
               "saturation_s", "stuck_samples", "stuck_du_v", "read_timeout_s",
               "overrun_budget", "grace_s", "pace", "latency_samples", "realtime",
               "rt_priority", "cpu", "fault_latch", "max_stall_ms", "max_consecutive_missed",
               "max_missed_fraction")


def _device(section: Section | None):
    """The ``device:`` section (:class:`~piezoctl.config.schema.DeviceConfig`)."""
    from piezoctl.config.schema import DEVICE_AREFS, DeviceConfig

    d = DeviceConfig()
    if section is None:
        return d
    index = Interval(lo=0, hi=64)
    latch = d.fault_latch
    if "fault_latch" in section.nodes:
        node = section.nodes["fault_latch"]
        value = section.reader.value(node, section.sub("fault_latch"))
        if isinstance(value, str):
            latch = value
        elif value is not NO_VALUE:
            section.reader.report(line_of(node), section.sub("fault_latch"), "expected a file path",
                                  "a path, or empty for the default", value)
    return DeviceConfig(
        ai_subdevice=section.integer("ai_subdevice", d.ai_subdevice, index),
        ai_channel=section.integer("ai_channel", d.ai_channel, index),
        ai_range=section.integer("ai_range", d.ai_range, index),
        ai_range_v=section.pair("ai_range_v", d.ai_range_v),
        ai_bits=section.integer("ai_bits", d.ai_bits, Interval(lo=8, hi=24)),
        ao_subdevice=section.integer("ao_subdevice", d.ao_subdevice, index),
        ao_channel=section.integer("ao_channel", d.ao_channel, index),
        ao_range=section.integer("ao_range", d.ao_range, index),
        ao_range_v=section.pair("ao_range_v", d.ao_range_v),
        ao_bits=section.integer("ao_bits", d.ao_bits, Interval(lo=8, hi=24)),
        aref=section.choice("aref", d.aref, DEVICE_AREFS),
        sensor_um_per_v=section.number("sensor_um_per_v", d.sensor_um_per_v, POSITIVE),
        sensor_offset_v=section.number("sensor_offset_v", d.sensor_offset_v, ANY),
        amplifier_gain=section.number("amplifier_gain", d.amplifier_gain, POSITIVE),
        amplifier_input_v=section.pair("amplifier_input_v", d.amplifier_input_v),
        amplifier_output_v=section.pair("amplifier_output_v", d.amplifier_output_v),
        envelope_v=section.pair("envelope_v", d.envelope_v),
        safe_v=section.number("safe_v", d.safe_v, ANY),
        slew_v_per_s=section.number("slew_v_per_s", d.slew_v_per_s, POSITIVE),
        ramp_v_per_s=section.number("ramp_v_per_s", d.ramp_v_per_s, POSITIVE),
        settle_s=section.number("settle_s", d.settle_s, NON_NEGATIVE),
        travel_margin_um=section.number("travel_margin_um", d.travel_margin_um, NON_NEGATIVE),
        following_error_um=section.number("following_error_um", d.following_error_um, POSITIVE),
        following_error_s=section.number("following_error_s", d.following_error_s, NON_NEGATIVE),
        saturation_s=section.number("saturation_s", d.saturation_s, NON_NEGATIVE),
        stuck_samples=section.integer("stuck_samples", d.stuck_samples, Interval(lo=2)),
        stuck_du_v=section.number("stuck_du_v", d.stuck_du_v, POSITIVE),
        read_timeout_s=section.number("read_timeout_s", d.read_timeout_s, POSITIVE),
        overrun_budget=section.integer("overrun_budget", d.overrun_budget, Interval(lo=0)),
        grace_s=section.number("grace_s", d.grace_s, NON_NEGATIVE),
        pace=section.boolean("pace", d.pace),
        latency_samples=section.integer("latency_samples", d.latency_samples, Interval(lo=0, hi=100)),
        realtime=section.boolean("realtime", d.realtime),
        rt_priority=section.integer("rt_priority", d.rt_priority, Interval(lo=1, hi=99)),
        cpu=section.integer("cpu", d.cpu, Interval(lo=-1)),
        fault_latch=latch,
        max_stall_ms=_nullable(section, "max_stall_ms", NON_NEGATIVE),
        max_consecutive_missed=_nullable(section, "max_consecutive_missed", Interval(lo=0), integer=True),
        max_missed_fraction=_nullable(section, "max_missed_fraction", Interval(lo=0, hi=1)),
    )


def _nullable(section: Section, key: str, rule, integer: bool = False):
    """A number that may be ``null`` (the device kind's default): None when absent or null."""
    if key not in section.nodes or section.nodes[key].tag == "tag:yaml.org,2002:null":
        return None
    read = section.reader.integer if integer else section.reader.number
    return read(section.nodes[key], section.sub(key), rule)


COMPARE_KEYS = ("controllers", "sweep", "executor", "workers", "thresholds", "traces",
                "saturation_frac")
_TRACES_RULE = "auto, all, none or first:N (N >= 0 an integer)"


def _compare(section: Section | None):
    """The ``compare:`` section (:class:`~piezoctl.config.schema.CompareConfig`).

    The sweep's paths and values are checked against the rest of the config
    when a compare is planned (:mod:`piezoctl.batch.sweep`); here only
    their shape: a mapping of dotted paths to non-empty lists.
    """
    import re

    from piezoctl.config.schema import COMPARE_EXECUTORS, CompareConfig

    d = CompareConfig()
    if section is None:
        return d
    reader = section.reader
    controllers = d.controllers
    if "controllers" in section.nodes:
        node, path = section.nodes["controllers"], section.sub("controllers")
        items = node.value if isinstance(node, yaml.SequenceNode) else [node]
        got = [reader.choice(item, f"{path}[{i}]", CONTROLLERS) for i, item in enumerate(items)]
        controllers = tuple(dict.fromkeys(c for c in got if c is not None))
    sweep: dict[str, tuple] = {}
    node = section.nodes.get("sweep")
    if node is not None and not isinstance(node, yaml.MappingNode):
        value = reader.value(node, section.sub("sweep"))
        if value is not NO_VALUE:
            reader.report(line_of(node), section.sub("sweep"), "expected a mapping",
                          "a mapping of dotted config paths to lists of values", value)
    elif node is not None:  # keys are free-form dotted paths: read them directly
        for key_node, value_node in node.value:
            key = reader.value(key_node, section.sub("sweep"))
            path = f"{section.sub('sweep')}.{key}"
            value = reader.value(value_node, path)
            if key is NO_VALUE or value is NO_VALUE:
                continue
            if not isinstance(key, str) or not re.fullmatch(r"[A-Za-z_][\w]*(\.[A-Za-z_][\w]*)+", key):
                reader.report(line_of(key_node), path, "is not a dotted config path",
                              "a path such as proposed.kp or stage.noise_v")
            elif not isinstance(value, list) or not value:
                reader.report(line_of(value_node), path, "expected a non-empty list of values",
                              "a list such as [3000, 6000, 12000]", value)
            else:
                sweep[key] = tuple(value)
    executor = d.executor
    if "executor" in section.nodes:
        node = section.nodes["executor"]
        value = reader.value(node, section.sub("executor"))
        if isinstance(value, str) and (value in COMPARE_EXECUTORS
                                       or re.fullmatch(r"(tcp|tls)://\S+", value)):
            executor = value
        elif value is not NO_VALUE:
            reader.report(line_of(node), section.sub("executor"), "is not a known executor",
                          ", ".join(COMPARE_EXECUTORS) + " or tcp://HOST:PORT", value)
    thresholds: dict[str, float] = {}
    limits = section.section("thresholds", CONTROLLERS, unknown="unknown controller")
    if limits is not None:
        for name in limits.nodes:
            x = limits.number(name, -1.0, POSITIVE)
            if x > 0:
                thresholds[name] = x
    traces = d.traces
    if "traces" in section.nodes:
        node = section.nodes["traces"]
        value = reader.value(node, section.sub("traces"))
        if isinstance(value, str) and re.fullmatch(r"auto|all|none|first:\d+", value):
            traces = value
        elif value is not NO_VALUE:
            reader.report(line_of(node), section.sub("traces"), "is not a traces policy",
                          _TRACES_RULE, value)
    return CompareConfig(
        controllers=controllers, sweep=sweep, executor=executor,
        workers=section.integer("workers", d.workers, Interval(lo=0, hi=1024)),
        thresholds=thresholds, traces=traces,
        saturation_frac=section.number("saturation_frac", d.saturation_frac,
                                       Interval(lo=0, hi=1, lo_open=True)),
    )


IDENTIFICATION_KEYS = ("amplitude_v", "offset_v", "band_hz", "duration_s", "settle_s", "segment_s",
                       "order", "zeros", "delay_s", "fit_delay", "min_coherence", "min_coverage")


def _identification(section: Section | None):
    """The ``identification:`` section (:class:`~piezoctl.config.schema.IdentificationConfig`)."""
    from piezoctl.config.schema import IdentificationConfig

    d = IdentificationConfig()
    if section is None:
        return d
    band = section.pair("band_hz", d.band_hz)
    if band[0] <= 0:
        section.reader.report(section.key_line("band_hz"), section.sub("band_hz"),
                              "must start above 0 Hz", "[lo, hi] with 0 < lo < hi", list(band))
        band = d.band_hz
    order = section.integer("order", d.order, Interval(lo=1, hi=12))
    zeros = section.integer("zeros", d.zeros, Interval(lo=0, hi=11))
    if zeros >= order:
        section.reader.report(section.key_line("zeros"), section.sub("zeros"),
                              f"must be below order = {order}", f"0 <= zeros < {order}", zeros)
        zeros = min(d.zeros, order - 1)
    return IdentificationConfig(
        amplitude_v=section.number("amplitude_v", d.amplitude_v, POSITIVE),
        offset_v=section.number("offset_v", d.offset_v, ANY),
        band_hz=band,
        duration_s=section.number("duration_s", d.duration_s, POSITIVE),
        settle_s=section.number("settle_s", d.settle_s, NON_NEGATIVE),
        segment_s=section.number("segment_s", d.segment_s, NON_NEGATIVE),
        order=order,
        zeros=zeros,
        delay_s=section.number("delay_s", d.delay_s, NON_NEGATIVE),
        fit_delay=section.boolean("fit_delay", d.fit_delay),
        min_coherence=section.number("min_coherence", d.min_coherence, Interval(lo=0, hi=1, hi_open=True)),
        min_coverage=section.number("min_coverage", d.min_coverage, Interval(lo=0, hi=1, lo_open=True)),
    )
