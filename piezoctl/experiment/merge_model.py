"""The identify → calibrate route as one step: a model with the large-signal b.

Eq 7 writes the feedforward as ``h = b |A_in/A_out| H`` and so assumes that
the b identified with the 0.1 V sweep (Section 2.1) is the gain of the 90 µm
loop the calibration measures.  On a piezo stack it is not: a small signal
moves no hysteresis element, and the small-signal gain is lower (on the
virtual stage w0·b = 4.19e5 against b = 5.53e5).  With identify's b, model (8)
misses the loop by a quarter and the controllers with it.

:func:`merge_model` keeps what the sweep measures well, the dynamics a1 and
a2, and takes the gain from what the calibration measures,
``b = a2 · |A_out/A_in|`` (the static gain of the large loop), and writes a
model file that a config can name (``model: runs/cal/model.yaml``), with the
provenance of both parts.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path

from piezoctl import __version__
from piezoctl.config.loader import load_config_text
from piezoctl.config.schema import Config, ModelParams
from piezoctl.experiment.calibrate import CalibrationResult, calibrate, validate


@dataclass(frozen=True)
class MergedModel:
    """A model with identify's a1, a2 and the calibration's large-signal b.

    Attributes
    ----------
    identified : ModelParams
        The model file given (``source`` is its path).
    merged : ModelParams
        a1, a2 from ``identified``; b = a2 · |A_out/A_in|.
    gain : float
        |A_out/A_in| of the calibration loop, sensor V per V.
    calibration : CalibrationResult
        The calibration run with the identified dynamics.
    error_identified_um, error_merged_um : float
        Largest |model (8) − stage loop| with identify's b and with the
        merged b, µm.
    """

    identified: ModelParams
    merged: ModelParams
    gain: float
    calibration: CalibrationResult
    error_identified_um: float
    error_merged_um: float

    @property
    def b_ratio(self) -> float:
        """Merged b over identified b (1.32 on the virtual stage)."""
        return self.merged.b / self.identified.b


def read_model_file(path: Path) -> ModelParams:
    """Read and validate a model file (``model.yaml`` of identify) as a config would.

    Raises
    ------
    ConfigError
        A missing file or a bad model, one line per problem.
    """
    path = Path(path).resolve()
    return load_config_text(f"model: {json.dumps(str(path))}\n", source="--model",
                            base_dir=path.parent).model


def merge_model(cfg: Config, model_file: Path, device=None) -> MergedModel:
    """Calibrate with the identified dynamics and merge the large-signal b into the model.

    Parameters
    ----------
    cfg : Config
        The experiment (reference, stage, calibration); its ``model`` is
        replaced by the file's.
    model_file : Path
        ``model.yaml`` from ``piezoctl identify`` (eq 4: order 2, no zeros).
    device : Device, optional
        Where to calibrate (default: the virtual stage).

    Returns
    -------
    MergedModel
    """
    identified = read_model_file(model_file)
    c = replace(cfg, model=identified)
    result = calibrate(c, device)
    h = result.hysteresis
    gain = h.a_out_v / h.a_in_v
    merged = ModelParams(a1=identified.a1, a2=identified.a2, b=identified.a2 * gain)
    error_merged = validate(replace(cfg, model=merged), result)
    result.model_error_um = error_merged
    return MergedModel(identified, merged, gain, result, validate(c, result), error_merged)


def _identify_errors(path: str | None) -> dict[str, str]:
    """identify's a1_se and a2_se (and b_se scaled by nothing: b is new), as written in its file."""
    import yaml

    try:
        raw = yaml.safe_load(Path(path).read_text()) if path else None
    except (OSError, yaml.YAMLError):
        return {}
    if not isinstance(raw, dict):
        return {}
    return {k: str(raw[k]) for k in ("a1_se", "a2_se") if k in raw and raw[k] is not None}


def merged_model_yaml(m: MergedModel, hysteresis_file: str) -> str:
    """Text of the merged ``model.yaml``, loadable as a config's ``model:``."""
    ident, merged = m.identified, m.merged
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    prov = (f"a1, a2: {ident.source} (piezoctl identify); b: a2 * |Aout/Ain| = {merged.a2:.6g} * "
            f"{m.gain:.6g} from the calibration in {hysteresis_file} (piezoctl calibrate --model)")
    lines = [
        "# Merged by piezoctl calibrate --model: identify's dynamics with the calibration's large-signal gain.",
        "# x'' + a1 x' + a2 x = b u (eq 4), x in sensor V (1 V = 10 um), u the amplifier input in V.",
        f"# a1, a2 from {ident.source}; identify's small-signal b = {ident.b:.6g} is replaced by",
        f"# b = a2 * |Aout/Ain| = {merged.b:.6g} ({m.b_ratio:.4g} x), the gain of the calibration loop that",
        "# eq 7 assumes; model (8) then misses the stage's loop by "
        f"{m.error_merged_um:.3g} um instead of {m.error_identified_um:.3g} um.",
        f"a1: {merged.a1:.9g}                # damping, 1/s (identify)",
        f"a2: {merged.a2:.9g}                # stiffness, 1/s^2 (identify)",
        f"b: {merged.b:.9g}                  # input gain, sensor V/s^2 per V (calibration)",
        *(f"{k}: {v}" for k, v in _identify_errors(ident.source).items()),
        "order: 2",
        "zeros: 0",
        f"data: {json.dumps(prov, ensure_ascii=False)}",
        f"identified_utc: {json.dumps(now)}",
        f"piezoctl_version: {json.dumps(__version__)}",
    ]
    return "\n".join(lines) + "\n"
