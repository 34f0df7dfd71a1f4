"""Continuous-time transfer-function models and their exact sampled behaviour.

A model is

    G(s) = (b_m s^m + ... + b_1 s + b_0) / (s^n + a_1 s^(n-1) + ... + a_n) · exp(-s τ),

with the input delay τ ≥ 0.  For n = 2, m = 0 it is eq (4),
``b / (s^2 + a1 s + a2)``.  The sampled data of a DAC/ADC set-up see this
model through a zero-order hold: the input is held over each sample ΔT.  The
exact discrete equivalent, including a fractional delay, is (Åström &
Wittenmark, *Computer-Controlled Systems*, sec. 2.3) with τ = (d + ε) ΔT,
0 ≤ ε < 1,

    x_{k+1} = Φ x_k + Γ1 u_{k-d} + Γ0 u_{k-d-1},    y_k = C x_k,
    Φ = e^{AΔT},  Γ1 = ∫_0^{(1-ε)ΔT} e^{Aσ} dσ B,
    Γ0 = e^{A(1-ε)ΔT} ∫_0^{εΔT} e^{Aσ} dσ B,

which is what the virtual stage does (``y_k`` is read before ``u_k`` is
applied).  Fitting against this, not against ``G(jω)``, removes the
half-sample ZOH lag (36° at 2 kHz with ΔT = 1e-4 s) from the estimate.

Coefficients are handled internally in *normalised frequency*
``s' = s/ω0`` so that a fourth-order model's a_4 ~ 1e15 does not ruin the
conditioning of the matrix exponential or of the fit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from piezoctl.errors import DataError
from piezoctl.jit import njit
from piezoctl.models.plant import zoh_block


class IdentifyError(DataError):
    """Data or settings from which no trustworthy model can be identified.

    A user-side problem: the CLI shows it as one line with exit code 2.
    """

    exit_code = 2


@dataclass(frozen=True)
class TransferModel:
    """``G(s) = num(s)/den(s) · exp(-s τ)`` in sensor V per amplifier-input V.

    Attributes
    ----------
    num : ndarray, shape (m+1,)
        Numerator coefficients, highest power first; ``num[-1]`` = b_0 in
        sensor V/(V·s^n) (for eq 4: b, 1/s^2).
    den : ndarray, shape (n+1,)
        Denominator coefficients, highest power first, ``den[0] == 1``:
        ``[1, a1, a2]`` for eq 4 (1/s, 1/s^2).
    delay_s : float
        Input delay τ, s.
    """

    num: np.ndarray
    den: np.ndarray
    delay_s: float = 0.0
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    @property
    def order(self) -> int:
        """Number of poles n."""
        return self.den.size - 1

    @property
    def zeros(self) -> int:
        """Number of zeros m."""
        return self.num.size - 1

    @property
    def static_gain(self) -> float:
        """G(0) = b_0 / a_n, sensor V per V."""
        return float(self.num[-1] / self.den[-1])

    def poles(self) -> np.ndarray:
        """Poles of G, rad/s (complex)."""
        return np.roots(self.den)

    def is_stable(self) -> bool:
        """All poles in the open left half-plane."""
        return bool(np.all(self.poles().real < 0))

    def resonances(self) -> list[tuple[float, float]]:
        """``(ω_n rad/s, ζ)`` of each complex pole pair and real pole, by ω_n."""
        out = []
        for p in self.poles():
            if p.imag < 0:
                continue
            wn = abs(p)
            out.append((float(wn), float(-p.real / wn) if wn > 0 else 1.0))
        return sorted(out)

    def frequency_response(self, freq_hz: np.ndarray) -> np.ndarray:
        """Continuous ``G(j2πf)`` with its delay (no sampling), complex."""
        s = 2j * np.pi * np.asarray(freq_hz, dtype=float)
        return np.polyval(self.num, s) / np.polyval(self.den, s) * np.exp(-s * self.delay_s)

    # -- sampled behaviour -------------------------------------------------

    def sampled(self, dt_s: float) -> SampledModel:
        """The exact ZOH equivalent at ΔT = ``dt_s`` s (cached)."""
        key = float(dt_s)
        if key not in self._cache:
            self._cache[key] = zoh_model(self, key)
        return self._cache[key]

    def zoh_response(self, freq_hz: np.ndarray, dt_s: float) -> np.ndarray:
        """Frequency response of the ZOH equivalent at ``freq_hz``: what sampled data measure."""
        return self.sampled(dt_s).frequency_response(freq_hz)

    def simulate(self, u: np.ndarray, dt_s: float, x0_input: float | None = None) -> np.ndarray:
        """Output for the sampled input ``u`` (V), ZOH, sensor V.

        Starts at rest, or in the steady state of the constant input
        ``x0_input`` (V) when given (for records that start in equilibrium
        away from zero).
        """
        return self.sampled(dt_s).simulate(u, x0_input)


@dataclass(frozen=True)
class SampledModel:
    """ZOH equivalent of a :class:`TransferModel`, see the module docstring.

    Attributes
    ----------
    phi : ndarray, shape (n, n)
    gamma1, gamma0 : ndarray, shape (n,)
    c : ndarray, shape (n,)
    delay_samples : int
        d, the whole samples of the delay.
    dt_s : float
    dc_gain : float
        G(0).
    """

    phi: np.ndarray
    gamma1: np.ndarray
    gamma0: np.ndarray
    c: np.ndarray
    delay_samples: int
    dt_s: float
    dc_gain: float

    def frequency_response(self, freq_hz: np.ndarray) -> np.ndarray:
        """``C (zI - Φ)^-1 (Γ1 + Γ0 z^-1) z^-d`` at ``z = exp(j2πfΔT)``."""
        z = np.exp(2j * np.pi * np.asarray(freq_hz, dtype=float) * self.dt_s)
        n = self.phi.shape[0]
        m = z[:, None, None] * np.eye(n) - self.phi
        g = self.gamma1[None, :] + self.gamma0[None, :] / z[:, None]
        x = np.linalg.solve(m, g[..., None])[..., 0]
        return (x @ self.c) * z ** (-self.delay_samples)

    def simulate(self, u: np.ndarray, x0_input: float | None = None) -> np.ndarray:
        """Run the recursion over ``u`` (V); returns y (sensor V), same length."""
        u = np.ascontiguousarray(u, dtype=float)
        u0 = 0.0 if x0_input is None else float(x0_input)
        n = self.phi.shape[0]
        x = np.zeros(n)
        if x0_input is not None:
            # Equilibrium x = Φx + (Γ1 + Γ0) u0.
            x = np.linalg.solve(np.eye(n) - self.phi, (self.gamma1 + self.gamma0) * u0)
        y = np.empty_like(u)
        _simulate(self.phi, self.gamma1, self.gamma0, self.c, self.delay_samples, u, u0, x, y)
        return y


@njit(cache=True)
def _simulate(phi, g1, g0, c, d, u, u0, x, y):  # pragma: no cover - compiled
    n = x.size
    xn = np.empty(n)
    for k in range(u.size):
        acc = 0.0
        for i in range(n):
            acc += c[i] * x[i]
        y[k] = acc
        a = u[k - d] if k - d >= 0 else u0
        b = u[k - d - 1] if k - d - 1 >= 0 else u0
        for i in range(n):
            s = g1[i] * a + g0[i] * b
            for j in range(n):
                s += phi[i, j] * x[j]
            xn[i] = s
        for i in range(n):
            x[i] = xn[i]


def scale_for(den: np.ndarray) -> float:
    """A frequency scale ω0 (rad/s) for normalising: ``a_n^(1/n)``, the poles' geometric mean."""
    n = den.size - 1
    return float(abs(den[-1]) ** (1.0 / n)) if n > 0 and den[-1] != 0 else 1.0


def normalise(num: np.ndarray, den: np.ndarray, w0: float) -> tuple[np.ndarray, np.ndarray]:
    """Coefficients of ``G̃(s') = G(ω0 s')`` with a monic denominator."""
    n, m = den.size - 1, num.size - 1
    dn = den / w0 ** np.arange(0, n + 1)
    nn = num * w0 ** (np.arange(m, -1, -1) - n)
    return nn, dn


def denormalise(nn: np.ndarray, dn: np.ndarray, w0: float) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`normalise`."""
    n, m = dn.size - 1, nn.size - 1
    return nn / w0 ** (np.arange(m, -1, -1) - n), dn * w0 ** np.arange(0, n + 1)


def zoh_model(model: TransferModel, dt_s: float) -> SampledModel:
    """Exact ZOH equivalent with fractional input delay, see the module docstring."""
    if not dt_s > 0:
        raise IdentifyError(f"sampling period {dt_s} s must be > 0")
    if model.delay_s < 0 or not np.isfinite(model.delay_s):
        raise IdentifyError(f"delay {model.delay_s} s must be finite and >= 0")
    w0 = scale_for(model.den)
    nn, dn = normalise(model.num, model.den, w0)
    n, m = dn.size - 1, nn.size - 1
    # Controllable canonical form of G̃ in normalised time t' = ω0 t.
    a = np.zeros((n, n))
    a[0, :] = -dn[1:]
    a[1:, :-1] = np.eye(n - 1)
    bvec = np.zeros(n)
    bvec[0] = 1.0
    c = np.zeros(n)
    c[n - m - 1:] = nn
    h = w0 * dt_s
    steps = model.delay_s / dt_s
    d = int(np.floor(steps + 1e-12))
    eps = min(max(steps - d, 0.0), 1.0)

    phi, _ = zoh_block(a, bvec, h)
    e1, g1 = zoh_block(a, bvec, (1.0 - eps) * h)
    _, ge = zoh_block(a, bvec, eps * h)
    g0 = e1 @ ge
    return SampledModel(phi=phi, gamma1=g1, gamma0=g0, c=c, delay_samples=d, dt_s=float(dt_s),
                        dc_gain=float(model.num[-1] / model.den[-1]))


def fit_percent(y: np.ndarray, y_hat: np.ndarray) -> float:
    """MATLAB's NRMSE fit, ``100 (1 - ||y - ŷ|| / ||y - mean(y)||)``, %."""
    y, y_hat = np.asarray(y, dtype=float), np.asarray(y_hat, dtype=float)
    den = np.linalg.norm(y - y.mean())
    if den == 0:
        return float("nan")
    return float(100.0 * (1.0 - np.linalg.norm(y - y_hat) / den))
