"""Periodic hip/knee reference gaits as Fourier series over gait phase.

A gait is one stride of hip and knee angle, periodic in the gait phase
``phase = (t / stride_time_s) mod 1``, with phase 0 at heel strike. Angles follow
the convention in :mod:`exo_core.model.kinematics` (``theta1`` hip flexion, ``theta2``
knee angle, negative in flexion), in radians; times in seconds.

Each joint angle is ``a0 + sum_k a_k cos(2 pi k phase) + b_k sin(2 pi k phase)``.
Velocity and acceleration are the analytic time derivatives of that series, so the
reference handed to the controller is smooth and exactly consistent with itself.
"""

import dataclasses
import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from exo_core.errors import ParameterError

TAU = 2.0 * math.pi

SPEED_MIN_M_S = 0.3
SPEED_MAX_M_S = 1.5
HEIGHT_MIN_M = 1.2
HEIGHT_MAX_M = 2.2

# Walk ratio (step length / cadence) of healthy adults, 6.38 mm per (step/min), which
# Rota et al. found independent of age, sex and speed over 0.55-1.67 m/s:
# Rota V, Perucca L, Simone A, Tesio L (2011), "Walk ratio (step length/cadence) as a
# summary index of neuromotor control of gait: application to multiple sclerosis",
# International Journal of Rehabilitation Research 34(3):265-269. The index is
# Sekiya & Nagasaki's (1998, Gait & Posture 7(3):225-227). In SI: metres per step/s.
WALK_RATIO_M_S_PER_STEP = 6.38e-3 * 60.0

Sample = tuple[float, float, float, float, float, float]


def _is_real(value: object) -> bool:
    """True for real numbers (numpy scalars included) but not for bools."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _coefficients(name: str, values: Sequence[float]) -> tuple[float, ...]:
    """Normalise one joint's coefficients to a tuple of finite floats of odd length."""
    try:
        coeffs = tuple(float(v) for v in values)
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, f"must be a sequence of numbers (radians): {exc}") from None
    if len(coeffs) % 2 != 1:
        raise ParameterError(
            name, f"needs 1 + 2*N values (mean, then cos/sin per harmonic), got {len(coeffs)}"
        )
    if not all(math.isfinite(c) for c in coeffs):
        raise ParameterError(name, "values must be finite")
    return coeffs


def _trig(x: np.ndarray, harmonics: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return k (harmonics,), cos(k x) and sin(k x), each (len(x), harmonics)."""
    k = np.arange(1, harmonics + 1, dtype=float)
    kx = np.outer(x, k)
    return k, np.cos(kx), np.sin(kx)


@dataclass(frozen=True, slots=True)
class FourierGait:
    """A periodic hip/knee reference: one Fourier series per joint over gait phase.

    Parameters
    ----------
    stride_time_s : float
        Duration of one stride (heel strike to heel strike of the same leg), s.
    hip_coeffs, knee_coeffs : sequence of float
        ``(a0, a1, b1, a2, b2, ..., aN, bN)`` in radians for ``theta1`` (hip) and
        ``theta2`` (knee); both the same length ``2N + 1``. Stored as tuples.
    source : str
        Where the gait came from, for display and provenance.
    """

    stride_time_s: float
    hip_coeffs: tuple[float, ...]
    knee_coeffs: tuple[float, ...]
    source: str = ""
    # Per-harmonic products precomputed for the 1 kHz scalar path (see sample()).
    _terms: tuple[tuple[float, ...], ...] = field(init=False, repr=False, compare=False)
    _rate_rad_s: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        stride = self.stride_time_s
        if not (_is_real(stride) and math.isfinite(stride) and stride > 0.0):
            raise ParameterError("stride_time_s", f"must be finite and > 0 s, got {stride}")
        stride = float(stride)
        hip = _coefficients("hip_coeffs", self.hip_coeffs)
        knee = _coefficients("knee_coeffs", self.knee_coeffs)
        if len(hip) != len(knee):
            raise ParameterError(
                "knee_coeffs", f"has {len(knee)} values but hip_coeffs has {len(hip)}"
            )
        if not isinstance(self.source, str):
            raise ParameterError("source", "must be a string")
        rate = TAU / stride
        terms = []
        for k in range(1, (len(hip) - 1) // 2 + 1):
            ah, bh, ak, bk = hip[2 * k - 1], hip[2 * k], knee[2 * k - 1], knee[2 * k]
            w, w2 = k * rate, (k * rate) ** 2
            terms.append((ah, bh, ak, bk, w * ah, w * bh, w * ak, w * bk,
                          w2 * ah, w2 * bh, w2 * ak, w2 * bk))  # fmt: skip
        object.__setattr__(self, "stride_time_s", stride)
        object.__setattr__(self, "hip_coeffs", hip)
        object.__setattr__(self, "knee_coeffs", knee)
        object.__setattr__(self, "_terms", tuple(terms))
        object.__setattr__(self, "_rate_rad_s", rate)

    @property
    def harmonics(self) -> int:
        """Number of harmonics N of each series."""
        return len(self._terms)

    def sample(self, t_s: float) -> Sample:
        """Reference state at time ``t_s`` (s), the scalar fast path.

        Returns ``(theta1, theta2, omega1, omega2, alpha1, alpha2)``: angles (rad),
        angular velocities (rad/s) and accelerations (rad/s^2) of hip and knee.
        """
        try:
            finite = math.isfinite(t_s)
        except TypeError:
            finite = False
        if not finite:
            raise ParameterError("t_s", f"must be a finite time in s, got {t_s}")
        x = self._rate_rad_s * (t_s % self.stride_time_s)
        c1, s1 = math.cos(x), math.sin(x)
        c, s = c1, s1
        th1, th2 = self.hip_coeffs[0], self.knee_coeffs[0]
        om1 = om2 = al1 = al2 = 0.0
        # cos(kx), sin(kx) by angle addition: two trig calls per sample, not 2N.
        for ah, bh, ak, bk, vah, vbh, vak, vbk, aah, abh, aak, abk in self._terms:
            th1 += ah * c + bh * s
            th2 += ak * c + bk * s
            om1 += vbh * c - vah * s
            om2 += vbk * c - vak * s
            al1 -= aah * c + abh * s
            al2 -= aak * c + abk * s
            c, s = c * c1 - s * s1, s * c1 + c * s1
        return th1, th2, om1, om2, al1, al2

    def evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised reference at times ``t_s`` (s), shape (n,).

        Returns ``(theta, omega, alpha)``, each (n, 2) with columns hip, knee, in
        rad, rad/s and rad/s^2.
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if t.ndim != 1:
            raise ParameterError("t_s", f"must be a 1-D array of times, got shape {t.shape}")
        if not np.all(np.isfinite(t)):
            raise ParameterError("t_s", "times must be finite")
        coeffs = np.array([self.hip_coeffs, self.knee_coeffs]).T  # (2N+1, 2)
        a, b = coeffs[1::2], coeffs[2::2]
        k, cos, sin = _trig(self._rate_rad_s * np.mod(t, self.stride_time_s), self.harmonics)
        w = (k * self._rate_rad_s)[:, None]
        theta = coeffs[0] + cos @ a + sin @ b
        omega = cos @ (w * b) - sin @ (w * a)
        alpha = -(cos @ (w**2 * a) + sin @ (w**2 * b))
        return theta, omega, alpha

    def cycle(self, n_samples: int = 1000) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """One stride sampled uniformly over [0, T): ``(t, theta, omega, alpha)``.

        ``t`` is (n_samples,) in s; the others are (n_samples, 2) as in evaluate().
        """
        if isinstance(n_samples, bool) or not isinstance(n_samples, int) or n_samples < 1:
            raise ParameterError("n_samples", f"must be an integer >= 1, got {n_samples!r}")
        t = np.arange(n_samples) * (self.stride_time_s / n_samples)
        return (t, *self.evaluate(t))

    def with_stride_time(self, stride_time_s: float) -> "FourierGait":
        """The same angle profile over phase, walked with another stride time (s).

        Velocities scale with 1/T and accelerations with 1/T^2.
        """
        return dataclasses.replace(self, stride_time_s=stride_time_s)

    @classmethod
    def fit(
        cls,
        phase: np.ndarray,
        theta: np.ndarray,
        stride_time_s: float,
        harmonics: int = 8,
        source: str = "",
    ) -> "FourierGait":
        """Least-squares Fourier fit to sampled joint angles.

        Parameters
        ----------
        phase : array_like, shape (n,)
            Gait phase of each sample, nominally in [0, 1); taken modulo 1.
        theta : array_like, shape (n, 2)
            Hip and knee angles (rad) at those phases.
        stride_time_s : float
            Stride time of the resulting gait, s.
        harmonics : int
            Harmonics N per joint; needs at least 2N + 1 distinct phases.
        source : str
            Provenance recorded on the gait.
        """
        if isinstance(harmonics, bool) or not isinstance(harmonics, int) or harmonics < 0:
            raise ParameterError("harmonics", f"must be an integer >= 0, got {harmonics!r}")
        p = np.asarray(phase, dtype=float)
        y = np.asarray(theta, dtype=float)
        if p.ndim != 1:
            raise ParameterError("phase", f"must have shape (n,), got {p.shape}")
        if y.shape != (p.size, 2):
            raise ParameterError("theta", f"must have shape ({p.size}, 2), got {y.shape}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(y))):
            raise ParameterError("theta", "phases and angles must be finite")
        p = np.mod(p, 1.0)
        distinct = np.unique(np.round(p, 12)).size
        if distinct < 2 * harmonics + 1:
            raise ParameterError(
                "phase",
                f"{harmonics} harmonics need at least {2 * harmonics + 1} distinct phases, "
                f"got {distinct}",
            )
        _, cos, sin = _trig(TAU * p, harmonics)
        design = np.hstack([np.ones((p.size, 1)), cos, sin])
        solution, *_ = np.linalg.lstsq(design, y, rcond=None)
        interleaved = np.empty((2 * harmonics + 1, 2))
        interleaved[0] = solution[0]
        interleaved[1::2] = solution[1 : harmonics + 1]
        interleaved[2::2] = solution[harmonics + 1 :]
        return cls(
            stride_time_s=stride_time_s,
            hip_coeffs=tuple(interleaved[:, 0].tolist()),
            knee_coeffs=tuple(interleaved[:, 1].tolist()),
            source=source,
        )


def _in_range(name: str, value: float, low: float, high: float, unit: str) -> float:
    """Return ``value`` as a float if it is a real number in [low, high], else raise."""
    if not (_is_real(value) and low <= value <= high):
        raise ParameterError(name, f"must be between {low} and {high} {unit}, got {value}")
    return float(value)


def stride_time_for_speed(speed_m_s: float, height_m: float = 1.746) -> float:
    """Stride time (s) of an adult walking at ``speed_m_s`` (m/s), 0.3-1.5 m/s.

    Uses a constant walk ratio ``r`` (step length / cadence, ``WALK_RATIO_M_S_PER_STEP``):
    with step length ``L = r f`` and speed ``v = L f``, the step frequency is
    ``f = sqrt(v / r)`` and the stride (two steps) lasts ``2 / f``. This gives
    2.26 s at 0.3 m/s, 1.66 s at 2 km/h, 1.24 s at 1.0 m/s and 1.01 s at 1.5 m/s.
    Rota et al. measured the ratio down to 0.55 m/s; below that it is an extrapolation.

    ``height_m`` (1.2-2.2 m) is checked but does not change the result: Rota et al.
    report the ratio already normalised for stature, with no height term left.
    """
    speed = _in_range("speed_m_s", speed_m_s, SPEED_MIN_M_S, SPEED_MAX_M_S, "m/s")
    _in_range("height_m", height_m, HEIGHT_MIN_M, HEIGHT_MAX_M, "m")
    return 2.0 * math.sqrt(WALK_RATIO_M_S_PER_STEP / speed)


# OpenSim's normal gait, /work/shared/reference/opensim/normal.mot (columns hip_flexion_r
# and knee_angle_r, degrees, 51 rows over one stride t = 0..1 s starting at heel strike).
# Obtained offline with FourierGait.fit(t mod 1, radians(angles), 1.0, harmonics=8) over all
# 51 rows, so the last row (which nearly repeats the first) closes the cycle. Residual over
# the 51 rows: hip 0.027 deg RMS (max 0.10 deg), knee 0.062 deg RMS (max 0.17 deg).
_NORMAL_HIP = (
    0.1342020918, 0.3614358927, -0.0662686678, -0.0643848001, -0.0166084451,
    0.0013740072, 0.0272918073, -0.0019109362, -0.0024681281, -0.0031365352,
    0.0034643307, 0.0017266784, 0.0006588513, -0.0004442878, -0.0004321793,
    0.0004771392, -0.0000047951,
)  # fmt: skip
_NORMAL_KNEE = (
    -0.3544557679, 0.0315467111, 0.3382849075, 0.2413726632, -0.1446659198,
    -0.0002335633, -0.0786769604, 0.0121448755, -0.0087355990, 0.0058190161,
    -0.0142224481, -0.0042354395, -0.0025779932, 0.0000469212, 0.0002593616,
    -0.0012779502, -0.0005304566,
)  # fmt: skip


def normal_gait(speed_m_s: float = 2.0 / 3.6, height_m: float = 1.746) -> FourierGait:
    """OpenSim's normal gait walked at ``speed_m_s`` (0.3-1.5 m/s) by a ``height_m`` adult.

    The angle profile over phase is the same at every speed (real gait widens its
    range of motion with speed; this reference does not); the stride time comes from
    :func:`stride_time_for_speed`.
    """
    return FourierGait(
        stride_time_s=stride_time_for_speed(speed_m_s, height_m),
        hip_coeffs=_NORMAL_HIP,
        knee_coeffs=_NORMAL_KNEE,
        source=f"OpenSim normal.mot, 8-harmonic fit, at {float(speed_m_s):.3g} m/s",
    )
