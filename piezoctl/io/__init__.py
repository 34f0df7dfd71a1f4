"""Files: HDF5 traces, hysteresis tables, run folders."""
