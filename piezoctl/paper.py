"""The paper's published tracking errors, in one place.

Every MAE is the mean absolute tracking error over a 5-s run of the 90 µm
sinusoid, in µm, as printed in the paper:

* :data:`SIMULATED_MAE_UM`: Section 5 (MATLAB/Simulink, eq 60), given for the
  proposed and the observer-based controller at 10 and 30 rad/s only;
* :data:`EXPERIMENTAL_MAE_UM`: Table 2 (the P-517.3CD stage, Section 6.2), for
  all three controllers at 10, 30 and 50 rad/s.

The text of Section 6.2 quotes the proposed controller's 50 rad/s MAE once as
0.4247 µm and twice (Table 2 and the ratio paragraph) as 0.4274 µm; we keep
Table 2's 0.4274.  ``piezoctl compare`` prints our MAE beside these, and the
report reuses them.
"""

from __future__ import annotations

#: Section 5, simulated MAE in µm: controller -> {ω in rad/s: MAE}.
SIMULATED_MAE_UM: dict[str, dict[float, float]] = {
    "observer": {10.0: 0.0022, 30.0: 0.0174},
    "proposed": {10.0: 0.0008, 30.0: 0.0054},
}

#: Table 2, experimental MAE in µm: controller -> {ω in rad/s: MAE}.
EXPERIMENTAL_MAE_UM: dict[str, dict[float, float]] = {
    "emk": {10.0: 1.8525, 30.0: 0.9135, 50.0: 1.5036},
    "observer": {10.0: 0.1607, 30.0: 0.5228, 50.0: 1.1927},
    "proposed": {10.0: 0.1418, 30.0: 0.2885, 50.0: 0.4274},
}

#: Where each set of values comes from.
SOURCES: dict[str, str] = {
    "simulated": "Section 5 (simulation, eq 60)",
    "experimental": "Table 2 (P-517.3CD stage, Section 6.2)",
}

#: Names the paper uses for the controllers.
PAPER_NAMES: dict[str, str] = {"emk": "EMK", "observer": "observer-based", "proposed": "proposed"}


def paper_mae_um(kind: str, controller: str, omega_rad_s: float) -> float | None:
    """The paper's MAE for one controller and ω, or None where it gives none.

    Parameters
    ----------
    kind : {'simulated', 'experimental'}
        Section 5 or Table 2.
    controller : str
        ``emk``, ``observer`` or ``proposed`` (others: None).
    omega_rad_s : float
        Angular velocity, rad/s.

    Returns
    -------
    float or None
        MAE in µm.
    """
    table = {"simulated": SIMULATED_MAE_UM, "experimental": EXPERIMENTAL_MAE_UM}[kind]
    return table.get(controller, {}).get(float(omega_rad_s))


def paper_ratio(kind: str, numerator: str, denominator: str, omega_rad_s: float) -> float | None:
    """Ratio of two controllers' paper MAE at ω (e.g. observer/proposed), or None.

    The paper quotes observer/proposed as 2.75 and 3.22 (Section 5, 10 and
    30 rad/s) and 1.13, 1.81 and 2.79 (Section 6.2, 10, 30 and 50 rad/s).
    """
    a = paper_mae_um(kind, numerator, omega_rad_s)
    b = paper_mae_um(kind, denominator, omega_rad_s)
    return None if a is None or b is None else a / b
