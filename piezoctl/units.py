"""Units used throughout piezoctl.

Internally positions are in *sensor volts* exactly as in eq (4) of the paper:
the capacitive sensor of the P-517.3CD gives 1 V per 10 µm.  The identified
model ``b / (s^2 + a1 s + a2)`` maps amplifier-input volts to sensor volts, and
its coefficients are only valid in those units (with x in µm the identified b
makes every controller unstable).  Users see µm at every boundary: configs,
printed tables and HDF5 traces.
"""

from __future__ import annotations

#: Sensor scale of the P-517.3CD with the E-505 sensor module, µm per volt.
UM_PER_V: float = 10.0
#: Input range of the PI E-505 amplifier, V: the default envelope of every output to it.
AMPLIFIER_INPUT_V: tuple[float, float] = (-2.0, 12.0)


def um_to_v(x_um):
    """Convert a position from µm to sensor volts (scalar or array)."""
    if isinstance(x_um, (int, float)):
        return float(x_um) / UM_PER_V
    import numpy as np  # not at import: the config (which imports this module) needs no numpy

    return np.asarray(x_um, dtype=float) / UM_PER_V if np.ndim(x_um) else float(x_um) / UM_PER_V
