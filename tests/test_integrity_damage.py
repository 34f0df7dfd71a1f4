"""Damaged files: parts are recomputed, inputs refused with one line, never used as they are (issue 15, 9)."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
from conftest import PAPER
from typer.testing import CliRunner

from piezoctl.cli import app
from piezoctl.errors import DataError
from piezoctl.io.hysteresis_file import read_hysteresis_file, save_hysteresis
from piezoctl.models.static import StaticHysteresis

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def compare_args(out):
    return ("compare", PAPER, "-c", "emk", "-w", "10,30", "-d", "0.05", "--scheduler", "serial",
            "--no-report", "--json", "--out", out)


def read_all(path):
    """Every dataset of an HDF5 file, read (fletcher32 and gzip checked): name -> array."""
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("cmp") / "cmp"
    r = invoke(*compare_args(out))
    assert r.exit_code == 0, r.output
    return out, read_all(out / "traces.h5"), json.loads((out / "mae.json").read_text())["rows"]


def _flip(path, where=0.5):
    raw = bytearray(path.read_bytes())
    raw[int(len(raw) * where)] ^= 0x10
    path.write_bytes(bytes(raw))


def _change_a_digit(path):
    summary = json.loads(path.read_text())
    text = path.read_text()
    value = repr(summary["mae_um"])
    # the first decimal of the MAE: still valid JSON, and a different double (a change in the
    # 17th significant digit may round back to the same value, which is no damage at all)
    i = text.index(value) + value.index(".") + 1
    path.write_text(text[:i] + ("1" if text[i] != "1" else "2") + text[i + 1:])


DAMAGE = {
    "h5 truncated": lambda h5, js: h5.write_bytes(h5.read_bytes()[: h5.stat().st_size // 2]),
    "h5 empty": lambda h5, js: h5.write_bytes(b""),
    "h5 bit flipped": lambda h5, js: _flip(h5),
    "h5 bit flipped in its metadata": lambda h5, js: _flip(h5, 0.01),
    "json null": lambda h5, js: js.write_text("null\n"),
    "json a list": lambda h5, js: js.write_text("[1, 2]\n"),
    "json truncated": lambda h5, js: js.write_text(js.read_text()[:40]),
    "json value changed": lambda h5, js: _change_a_digit(js),
}


@pytest.mark.parametrize("kind", DAMAGE)
def test_damaged_part_is_recomputed_with_a_note(finished, tmp_path, kind):
    base, traces, rows = finished
    out = tmp_path / "cmp"
    shutil.copytree(base, out)
    victim = sorted((out / "parts").glob("*.json"))[0]
    DAMAGE[kind](victim.with_suffix(".h5"), victim)
    r = invoke(*compare_args(out))
    assert r.exit_code == 0, r.output
    assert "Traceback" not in r.output
    notes = [ln for ln in r.output.splitlines() if ln.startswith("note: damaged part recomputed:")]
    assert len(notes) == 1 and victim.name in notes[0], r.output
    report = json.loads(r.output.splitlines()[-1])
    assert report["computed"] == 1 and report["reused"] == 1
    # the rebuilt traces.h5 reads whole and holds what the undamaged compare computed
    again = read_all(out / "traces.h5")
    assert again.keys() == traces.keys()
    for name, data in traces.items():
        np.testing.assert_array_equal(again[name], data)
    assert json.loads((out / "mae.json").read_text())["rows"] == rows


# -- hysteresis.h5 ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def table_file(tmp_path_factory):
    rng = np.random.default_rng(7)
    table = StaticHysteresis(h1_v=np.cumsum(rng.standard_normal(256)) * 0.1, a_in_v=2.5, a_out_v=1.75,
                             meta={"omega_rad_s": 1.0, "periods": 3})
    path = tmp_path_factory.mktemp("hys") / "hysteresis.h5"
    save_hysteresis(path, table, rng.standard_normal(256), rng.standard_normal(256))
    return path, read_hysteresis_file(path)


def _same(a, b) -> bool:
    (ta, ua, ya, _), (tb, ub, yb, _) = a, b
    return (np.array_equal(ta.h1_v, tb.h1_v) and ta.a_in_v == tb.a_in_v and ta.a_out_v == tb.a_out_v
            and ta.meta == tb.meta and np.array_equal(ua, ub) and np.array_equal(ya, yb))


def _targets(path) -> dict[str, int]:
    """Byte offsets of things that matter: inside h1's data, in a_in_v's value, in a_out_v's value."""
    raw = path.read_bytes()
    with h5py.File(path, "r") as f:
        info = f["h1"].id.get_chunk_info(0)
        h1_at = info.byte_offset + info.size // 2
    return {"h1 data": h1_at, "a_in_v": raw.index(np.float64(2.5).tobytes()) + 6,
            "a_out_v": raw.index(np.float64(1.75).tobytes()) + 6}


def test_hysteresis_flipped_data_or_metadata_is_refused(table_file, tmp_path):
    path, good = table_file
    raw = path.read_bytes()
    for what, at in _targets(path).items():
        bad = bytearray(raw)
        bad[at] ^= 0x04
        damaged = tmp_path / "hysteresis.h5"
        damaged.write_bytes(bytes(bad))
        with pytest.raises(DataError, match=r"hysteresis\.h5: damaged hysteresis file") as info:
            read_hysteresis_file(damaged)
        assert "\n" not in str(info.value), what


def test_any_single_bit_flip_is_refused_or_harmless(table_file, tmp_path):
    """300 seeded flips anywhere in the file: a one-line DataError, or exactly the same table."""
    path, good = table_file
    raw = path.read_bytes()
    rng = np.random.default_rng(15)
    damaged = tmp_path / "hysteresis.h5"
    refused = 0
    for at in rng.integers(0, len(raw), 300):
        bad = bytearray(raw)
        bad[at] ^= 1 << int(rng.integers(0, 8))
        damaged.write_bytes(bytes(bad))
        try:
            got = read_hysteresis_file(damaged)
        except DataError as exc:
            assert "\n" not in str(exc) and str(damaged) in str(exc)
            refused += 1
            continue
        assert _same(got, good), f"flip at byte {at} changed the table silently"
    assert refused > 250  # the user block's padding is the only harmless place, about 2 % of the file


def test_simulate_refuses_a_damaged_hysteresis_file(table_file, tmp_path):
    path, _ = table_file
    damaged = tmp_path / "hysteresis.h5"
    bad = bytearray(path.read_bytes())
    bad[_targets(path)["h1 data"]] ^= 0x01
    damaged.write_bytes(bytes(bad))
    r = invoke("simulate", "-d", "0.05", "--no-report", "--hysteresis", damaged, "--out", tmp_path / "run")
    assert r.exit_code == 1, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and str(damaged) in lines[0] and "damaged" in lines[0]
    assert "Traceback" not in r.output and not (tmp_path / "run").exists()


def test_written_files_carry_checksums(tmp_path):
    """traces.h5 of simulate: fletcher32 on every dataset and the user-block digest."""
    from piezoctl.io.hdf5 import MAGIC, verified_bytes

    r = invoke("simulate", "-d", "0.05", "--no-report", "--out", tmp_path / "run")
    assert r.exit_code == 0, r.output
    for name in ("traces.h5", "hysteresis.h5"):
        path = tmp_path / "run" / name
        assert path.read_bytes().startswith(MAGIC)
        verified_bytes(path)
        with h5py.File(path, "r") as f:
            names: list[str] = []
            f.visit(names.append)
            datasets = [f[n] for n in names if isinstance(f[n], h5py.Dataset)]
            assert datasets and all(d.fletcher32 for d in datasets), name
