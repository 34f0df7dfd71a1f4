"""Where traces are compressed: gzip where it pays, raw elsewhere, fletcher32 everywhere.

The truth is zlib itself on the whole array (not the probe the choice is
made on) and HDF5 reading back what was written.
"""

import io
import zlib

import h5py
import numpy as np
import pytest

from piezoctl.io.hdf5 import COMPRESS_BELOW, DATASET_OPTIONS, RAW_OPTIONS, dataset_options


def _whole_ratio(a: np.ndarray) -> float:
    raw = np.ascontiguousarray(a).view(np.uint8).reshape(-1, a.dtype.itemsize).T.tobytes()
    return len(zlib.compress(raw, 1)) / len(raw)


def _cases():
    rng = np.random.default_rng(3)
    t = np.arange(50_000) * 1e-4
    return {
        "time axis": t,
        "ADC reading (16-bit codes)": np.round((5 + 4 * np.sin(30 * t) + 1e-3 * rng.standard_normal(t.size))
                                               * 65536 / 20) * 20 / 65536,
        "constant": np.full(t.size, 0.25),
        "noisy controller output": 5 + 4 * np.sin(30 * t) + 1e-3 * rng.standard_normal(t.size),
        "white noise": rng.standard_normal(t.size),
    }


@pytest.mark.parametrize("name", list(_cases()))
def test_gzip_is_kept_exactly_where_the_whole_array_compresses_well(name):
    a = _cases()[name]
    opts = dataset_options(a)
    ratio = _whole_ratio(a)
    if opts is DATASET_OPTIONS:
        assert ratio <= COMPRESS_BELOW + 0.05, (name, ratio)
    else:
        assert opts is RAW_OPTIONS and ratio > COMPRESS_BELOW - 0.05, (name, ratio)
    expected = {"time axis": DATASET_OPTIONS, "ADC reading (16-bit codes)": DATASET_OPTIONS,
                "constant": DATASET_OPTIONS, "noisy controller output": RAW_OPTIONS,
                "white noise": RAW_OPTIONS}[name]
    assert opts is expected


def test_small_arrays_are_always_compressed():
    assert dataset_options(np.random.default_rng(0).standard_normal(100)) is DATASET_OPTIONS


@pytest.mark.parametrize("name", list(_cases()))
def test_either_choice_reads_back_exactly_and_is_checksummed(name):
    a = _cases()[name]
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        f.create_dataset("a", data=a, **dataset_options(a))
    with h5py.File(io.BytesIO(buf.getvalue()), "r") as f:
        assert f["a"].fletcher32
        np.testing.assert_array_equal(f["a"][()], a)
