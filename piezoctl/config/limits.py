"""Names and limits every config section shares.

The bounds are what is physically and numerically meaningful for a 90 µm
stage sampled at 1 Hz..1 MHz (see :mod:`piezoctl.config.schema`).
"""

from pydantic import ConfigDict

CONTROLLERS = ("emk", "observer", "proposed", "pid")

#: Every section refuses keys it does not declare.
STRICT = ConfigDict(extra="forbid", validate_by_name=True, validate_by_alias=True)

#: Largest gain accepted (λ, α, k1, kp, kq, ρ, ...): far beyond any stable design at 1 MHz,
#: small enough that products with states and ΔT stay finite.
GAIN_MAX = 1.0e9
#: Largest angular velocity, rad/s (10 kHz sampling resolves a sine up to ~6e3 rad/s).
OMEGA_MAX = 1.0e4
#: Voltages anywhere in the chain, V (the E-505 output reaches 130 V).
VOLTS_MAX = 1.0e3
#: Positions, µm (the P-517.3CD travels 100 µm).
UM_MAX = 1.0e4
#: Longest run, s (an hour of 10 kHz samples is 36 M samples).
DURATION_MAX_S = 3600.0
#: Voltage bounds of a field in V.
VOLTS = {"ge": -VOLTS_MAX, "le": VOLTS_MAX}
