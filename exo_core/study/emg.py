"""Surface EMG: synthetic signals, the paper's linear envelope, gait-cycle averages, CSV.

Processing (paper, Sec. II): band-pass Butterworth, fourth order, 30-450 Hz; full-wave
rectification; low-pass Butterworth, second order, 4 Hz. "Fourth order" is read as
the order of the band-pass transfer function, which is scipy's ``N = 2`` (scipy and
MATLAB double ``N`` for a band-pass); a band-pass and a low-pass of these orders put
their -3 dB points exactly at the stated frequencies whatever the reading.

- Offline (:func:`envelope`) filters run forward and backward (``sosfiltfilt``): no
  phase lag, but the magnitude is squared, so a filter designed at the stated cut-offs
  would be 6 dB down there. Here the -3 dB point of a zero-phase filter is where its
  effective (two-pass) gain ``|H|^2`` is 1/sqrt(2), and the single pass is designed so
  that this point lands on 30, 450 and 4 Hz: Winter's correction for two-pass filters
  (Winter DA, *Biomechanics and Motor Control of Human Movement*, 4th ed., Wiley 2009,
  Sec. 3.4.4), here exact for the bilinear Butterworth (see :func:`bandpass_sos`).
- Live (:class:`LiveEnvelope`) filters run once, causally, with their state kept
  between blocks, designed at the stated cut-offs: -3 dB there, with phase lag.

Synthetic EMG (:func:`synthesize_emg`) is Gaussian noise in the band where surface EMG
has its energy, scaled by activation, plus white sensor noise. De Luca CJ (2002),
*Surface electromyography: detection and recording* (Delsys Inc.): amplitude 0-1.5 mV
RMS, usable energy 0-500 Hz, dominant 50-150 Hz. Amplitude is taken as proportional to
activation, which holds for some muscles and not others (Lawrence JH, De Luca CJ 1983,
J. Appl. Physiol. 54(6):1653-1659).

Cycle normalization (:func:`normalize_cycles`) cuts the signal at heel strikes,
resamples every stride to 0-100 % (101 points) and averages across strides.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from numbers import Real

import numpy as np
from scipy import signal

from exo_core.errors import ParameterError, check_number
from exo_core.model.textsource import read_text_source

FS_HZ = 2000.0
BANDPASS_HZ = (30.0, 450.0)
BANDPASS_ORDER = 4  # of the transfer function: scipy's N = 2
LOWPASS_HZ = 4.0
LOWPASS_ORDER = 2
CYCLE_POINTS = 101

FULL_SCALE_RMS_V = 1.5e-3  # De Luca (2002): surface EMG reaches about 1.5 mV RMS
SENSOR_NOISE_RMS_V = 5e-6  # an assumed electrode-amplifier noise floor, referred to input
EMG_BAND_HZ = (50.0, 150.0)  # De Luca (2002): the dominant band of surface EMG

MAX_FILE_BYTES = 256 * 1024 * 1024
SAMPLING_JITTER = 0.01  # largest deviation of a time step from the median, as a fraction
_HALF_POWER = math.sqrt(2.0) - 1.0  # |H|^2 = 1/sqrt(2) where (w/wc)^(2N) = sqrt(2) - 1


class EmgFileError(ValueError):
    """An EMG file cannot be read; the message names the line or column at fault."""


def _check_fs(fs_hz: float) -> float:
    if isinstance(fs_hz, bool) or not (isinstance(fs_hz, Real) and math.isfinite(fs_hz)):
        raise ParameterError("fs_hz", f"must be a finite sampling rate in Hz, got {fs_hz!r}")
    if fs_hz <= 2.0 * BANDPASS_HZ[1]:
        raise ParameterError(
            "fs_hz",
            f"must exceed {2.0 * BANDPASS_HZ[1]:g} Hz for a {BANDPASS_HZ[1]:g} Hz band "
            f"edge, got {fs_hz:g}",
        )
    return float(fs_hz)


def _warp(f_hz: float, fs_hz: float) -> float:
    return math.tan(math.pi * f_hz / fs_hz)


def _unwarp(w: float, fs_hz: float) -> float:
    return fs_hz / math.pi * math.atan(w)


def bandpass_sos(fs_hz: float = FS_HZ, zero_phase: bool = True) -> np.ndarray:
    """Second-order sections of the 30-450 Hz band-pass at ``fs_hz`` (Hz).

    With ``zero_phase`` the edges are moved so that the two-pass gain is -3 dB at 30 and
    450 Hz. A bilinear Butterworth band-pass has ``|H|^2 = 1 / (1 + q^(2N))`` with ``q =
    (w^2 - w0^2) / (B w)`` in warped frequency ``w = tan(pi f / fs)``; keeping ``w0^2 =
    w_a w_b`` and widening ``B`` to ``(w_b - w_a) / (sqrt(2) - 1)^(1/(2N))`` puts
    ``|H|^4 = 1/2`` at ``w_a`` and ``w_b``.
    """
    fs = _check_fs(fs_hz)
    n = BANDPASS_ORDER // 2
    low, high = BANDPASS_HZ
    if zero_phase:
        wa, wb = _warp(low, fs), _warp(high, fs)
        width = (wb - wa) / _HALF_POWER ** (1.0 / (2 * n))
        w1 = 0.5 * (-width + math.sqrt(width * width + 4.0 * wa * wb))
        low, high = _unwarp(w1, fs), _unwarp(w1 + width, fs)
    return signal.butter(n, [low, high], btype="bandpass", output="sos", fs=fs)


def lowpass_sos(fs_hz: float = FS_HZ, zero_phase: bool = True) -> np.ndarray:
    """Second-order sections of the 4 Hz envelope low-pass at ``fs_hz`` (Hz).

    With ``zero_phase`` the cut-off is raised to ``w_c = w_0 / (sqrt(2) - 1)^(1/(2N))``
    (warped frequencies, as in :func:`bandpass_sos`) so the two-pass gain is -3 dB at 4 Hz.
    """
    fs = _check_fs(fs_hz)
    cutoff = LOWPASS_HZ
    if zero_phase:
        cutoff = _unwarp(_warp(cutoff, fs) / _HALF_POWER ** (1.0 / (2 * LOWPASS_ORDER)), fs)
    return signal.butter(LOWPASS_ORDER, cutoff, btype="lowpass", output="sos", fs=fs)


def _signals(x, name: str = "emg") -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim not in (1, 2) or x.shape[0] < 1:
        raise ParameterError(name, f"must have shape (n,) or (n, channels), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ParameterError(name, "samples must be finite")
    return x


def envelope(emg, fs_hz: float = FS_HZ) -> np.ndarray:
    """Offline linear envelope: zero-phase band-pass, full-wave rectification, low-pass.

    ``emg`` is (n,) or (n, channels) sampled at ``fs_hz``, time along axis 0, in any
    unit (V); the envelope has the same shape and unit.
    """
    x = _signals(emg)
    band, low = bandpass_sos(fs_hz), lowpass_sos(fs_hz)
    # sosfiltfilt pads with 3 * (2 * sections + 1) samples; a shorter record cannot be
    # filtered without the padding running off its ends.
    needed = 3 * (2 * max(len(band), len(low)) + 1) + 1
    if x.shape[0] < needed:
        raise ParameterError("emg", f"needs at least {needed} samples, got {x.shape[0]}")
    return signal.sosfiltfilt(low, np.abs(signal.sosfiltfilt(band, x, axis=0)), axis=0)


class LiveEnvelope:
    """Causal linear envelope for streaming: feed blocks, get the envelope of each block.

    The filters are designed at the stated cut-offs (-3 dB at 30, 450 and 4 Hz, one
    pass) and start at rest; their state carries over between blocks, so any split of a
    recording into blocks gives the same samples as one call.
    """

    def __init__(self, n_channels: int = 1, fs_hz: float = FS_HZ):
        if isinstance(n_channels, bool) or not isinstance(n_channels, int) or n_channels < 1:
            raise ParameterError("n_channels", f"must be an integer >= 1, got {n_channels!r}")
        self.fs_hz = _check_fs(fs_hz)
        self.n_channels = n_channels
        self._band = bandpass_sos(fs_hz, zero_phase=False)
        self._low = lowpass_sos(fs_hz, zero_phase=False)
        self.reset()

    def reset(self) -> None:
        """Return both filters to rest (zero state)."""
        self._band_state = np.zeros((len(self._band), 2, self.n_channels))
        self._low_state = np.zeros((len(self._low), 2, self.n_channels))

    def process(self, block) -> np.ndarray:
        """Envelope of the next ``block`` of samples, shape (m, n_channels) (or (m,))."""
        x = _signals(block, "block")
        flat = x.ndim == 1
        x = x.reshape(x.shape[0], -1)
        if x.shape[1] != self.n_channels:
            raise ParameterError(
                "block", f"has {x.shape[1]} channels, this filter has {self.n_channels}"
            )
        band, self._band_state = signal.sosfilt(self._band, x, axis=0, zi=self._band_state)
        out, self._low_state = signal.sosfilt(self._low, np.abs(band), axis=0, zi=self._low_state)
        return out[:, 0] if flat else out


def synthesize_emg(
    activation,
    rng: np.random.Generator,
    fs_hz: float = FS_HZ,
    full_scale_rms_v: float = FULL_SCALE_RMS_V,
    noise_rms_v: float = SENSOR_NOISE_RMS_V,
) -> np.ndarray:
    """Synthetic surface EMG (V) for activations sampled at ``fs_hz``.

    ``activation`` is (n,) or (n, channels) in [0, 1]. Each channel is unit-RMS Gaussian
    noise band-limited to :data:`EMG_BAND_HZ` (a first-order Butterworth band-pass, so
    its skirts reach through the 0-500 Hz band), times ``full_scale_rms_v * activation``,
    plus white Gaussian sensor noise of ``noise_rms_v``. ``rng`` makes it reproducible.
    """
    a = _signals(activation, "activation")
    if np.any(a < 0.0) or np.any(a > 1.0):
        raise ParameterError("activation", "must lie in [0, 1]")
    if not isinstance(rng, np.random.Generator):
        raise ParameterError("rng", "must be a numpy.random.Generator (seeded for replay)")
    for name, value in (("full_scale_rms_v", full_scale_rms_v), ("noise_rms_v", noise_rms_v)):
        check_number(name, value, 0.0, unit="V")
    fs = _check_fs(fs_hz)
    shaping = signal.butter(1, EMG_BAND_HZ, btype="bandpass", output="sos", fs=fs)
    carrier = signal.sosfilt(shaping, rng.standard_normal(a.shape), axis=0)
    # Unit RMS from the shaping filter's noise gain, sum h^2, so that a short record is
    # not rescaled by its own sample variance.
    impulse = signal.sosfilt(shaping, np.r_[1.0, np.zeros(int(20 * fs) - 1)])
    carrier /= math.sqrt(float(np.sum(impulse * impulse)))
    return full_scale_rms_v * a * carrier + noise_rms_v * rng.standard_normal(a.shape)


def repeat_cycle(
    values, stride_time_s: float, n_strides: int, fs_hz: float = FS_HZ
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lay a one-stride profile end to end at ``fs_hz``: a periodic signal over strides.

    ``values`` is (m,) or (m, channels), sampled uniformly over one stride from heel
    strike (phase 0) up to but not including the next. Returns ``(t_s, signal,
    heel_strikes_s)``: times (n,) s, the profile linearly interpolated in phase at those
    times (n,) or (n, channels), and the ``n_strides + 1`` heel-strike times (s).
    """
    v = _signals(values, "values")
    check_number("stride_time_s", stride_time_s, 0.0, unit="s", open_low=True)
    if isinstance(n_strides, bool) or not isinstance(n_strides, int) or n_strides < 1:
        raise ParameterError("n_strides", f"must be an integer >= 1, got {n_strides!r}")
    fs = _check_fs(fs_hz)
    t = np.arange(math.ceil(n_strides * stride_time_s * fs) + 1) / fs
    phase = np.mod(t / stride_time_s, 1.0) * v.shape[0]
    closed = np.concatenate([v, v[:1]], axis=0)  # wrap, so the last stride closes
    grid = np.arange(v.shape[0] + 1)
    if v.ndim == 1:
        out = np.interp(phase, grid, closed)
    else:
        out = np.column_stack([np.interp(phase, grid, closed[:, j]) for j in range(v.shape[1])])
    return t, out, stride_time_s * np.arange(n_strides + 1)


@dataclass(frozen=True, slots=True, eq=False)
class CycleAverage:
    """Signal averaged over strides on a 0-100 % gait-cycle axis.

    ``percent`` (p,) 0-100; ``strides`` (k, p) or (k, p, channels), one row per stride;
    ``mean`` and ``sd`` (p,) or (p, channels) across strides (``sd`` with ``ddof=1``,
    NaN when there is a single stride).
    """

    percent: np.ndarray
    strides: np.ndarray
    mean: np.ndarray
    sd: np.ndarray


def normalize_cycles(t_s, x, heel_strikes_s, n_points: int = CYCLE_POINTS) -> CycleAverage:
    """Cut ``x`` at heel strikes and resample every stride to ``n_points`` over 0-100 %.

    ``t_s`` (n,) s, increasing; ``x`` (n,) or (n, channels); ``heel_strikes_s`` at least
    two increasing times within ``t_s``. Stride k runs from strike k to strike k + 1 and
    is sampled at both ends (0 % and 100 %) by linear interpolation.
    """
    t = _signals(t_s, "t_s")
    if t.ndim != 1 or t.size < 2 or np.any(np.diff(t) <= 0.0):
        raise ParameterError("t_s", "must be a 1-D array of at least 2 increasing times")
    values = _signals(x, "x")
    if values.shape[0] != t.size:
        raise ParameterError("x", f"has {values.shape[0]} samples but t_s has {t.size}")
    strikes = _signals(heel_strikes_s, "heel_strikes_s")
    if strikes.ndim != 1 or strikes.size < 2 or np.any(np.diff(strikes) <= 0.0):
        raise ParameterError("heel_strikes_s", "needs at least 2 increasing heel-strike times")
    if strikes[0] < t[0] or strikes[-1] > t[-1]:
        raise ParameterError(
            "heel_strikes_s",
            f"must lie within the record, {t[0]:g}-{t[-1]:g} s; got {strikes[0]:g}-{strikes[-1]:g}",
        )
    if isinstance(n_points, bool) or not isinstance(n_points, int) or n_points < 2:
        raise ParameterError("n_points", f"must be an integer >= 2, got {n_points!r}")
    fraction = np.linspace(0.0, 1.0, n_points)
    times = strikes[:-1, None] + fraction[None, :] * np.diff(strikes)[:, None]  # (k, p)
    if values.ndim == 1:
        strides = np.interp(times, t, values)
    else:
        strides = np.stack([np.interp(times, t, values[:, j]) for j in range(values.shape[1])], -1)
    sd = strides.std(axis=0, ddof=1) if strides.shape[0] > 1 else np.full(strides.shape[1:], np.nan)
    return CycleAverage(percent=100.0 * fraction, strides=strides, mean=strides.mean(axis=0), sd=sd)


def cycle_profile(phase_pct, values, n_points: int = CYCLE_POINTS) -> np.ndarray:
    """A periodic profile sampled at ``phase_pct`` (0-100 %), resampled at ``n_points``.

    For a simulation line (e.g. a muscle force over one cycle, 0 <= phase < 100) on the
    axis of :func:`normalize_cycles`; the point at 100 % wraps to the first sample.
    """
    phase = _signals(phase_pct, "phase_pct")
    v = _signals(values, "values")
    if phase.ndim != 1 or v.shape[0] != phase.size:
        raise ParameterError("values", f"must have {phase.size} samples along axis 0")
    grid = np.linspace(0.0, 100.0, n_points)
    if v.ndim == 1:
        return np.interp(grid, phase, v, period=100.0)
    return np.column_stack(
        [np.interp(grid, phase, v[:, j], period=100.0) for j in range(v.shape[1])]
    )


def pearson_r(x, y) -> float:
    """Pearson correlation of two equally long 1-D series; NaN if either is constant."""
    a, b = _signals(x, "x"), _signals(y, "y")
    if a.ndim != 1 or a.shape != b.shape or a.size < 2:
        raise ParameterError("y", f"must be 1-D and as long as x ({a.shape}), got {b.shape}")
    a, b = a - a.mean(), b - b.mean()
    denominator = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / denominator if denominator > 0.0 else math.nan


@dataclass(frozen=True, slots=True, eq=False)
class EmgComparison:
    """Cycle-averaged envelopes and their correlation with estimated forces.

    ``cycle``: the envelopes' :class:`CycleAverage`, channels along the last axis;
    ``r``: Pearson r of each channel's mean envelope with its force profile, by name.
    """

    channels: tuple[str, ...]
    cycle: CycleAverage
    r: dict[str, float]


def compare_with_forces(
    t_s, emg, heel_strikes_s, forces: dict[str, np.ndarray], channels: tuple[str, ...],
    fs_hz: float = FS_HZ,
) -> EmgComparison:  # fmt: skip
    """Envelope raw ``emg`` (n, channels), average it over strides, correlate with forces.

    ``forces`` maps channel names to force profiles over 0-100 % with
    :data:`CYCLE_POINTS` points (:func:`cycle_profile`); channels without one get no r.
    """
    x = _signals(emg)
    x = x.reshape(x.shape[0], -1)
    if len(channels) != x.shape[1]:
        raise ParameterError("channels", f"names {len(channels)} channels, emg has {x.shape[1]}")
    cycle = normalize_cycles(t_s, envelope(x, fs_hz), heel_strikes_s)
    r = {}
    for j, name in enumerate(channels):
        if name in forces:
            r[name] = pearson_r(cycle.mean[:, j], forces[name])
    return EmgComparison(channels=tuple(channels), cycle=cycle, r=r)


@dataclass(frozen=True, slots=True, eq=False)
class EmgRecording:
    """EMG read from a file: ``time_s`` (n,), ``samples`` (n, channels), ``fs_hz``."""

    time_s: np.ndarray
    samples: np.ndarray
    channels: tuple[str, ...]
    fs_hz: float
    source: str

    def compare_with_forces(self, heel_strikes_s, forces: dict[str, np.ndarray]) -> EmgComparison:
        """:func:`compare_with_forces` on this recording: the same analysis as synthetic EMG."""
        return compare_with_forces(
            self.time_s, self.samples, heel_strikes_s, forces, self.channels, self.fs_hz
        )


def read_emg_csv(source: str | os.PathLike) -> EmgRecording:
    """Read EMG from CSV: a header row, then one row per sample, comma-separated.

    The first column is time in seconds (named ``time`` or ``time_s``); every other
    column is a channel (in V, or any unit: r does not depend on it). Blank lines and
    lines starting with ``#`` are skipped. Times must increase by a constant step (within
    1 %); the sampling rate is its inverse and must exceed 900 Hz for the 450 Hz edge.

    Raises
    ------
    EmgFileError
        If the file cannot be read or is malformed; the message names the line and
        column at fault.
    """
    text, name = read_text_source(
        source, kind="EMG file", error=EmgFileError, max_bytes=MAX_FILE_BYTES
    )
    rows = [
        (number, line)
        for number, line in enumerate(text.splitlines(), 1)
        if line.strip() and not line.lstrip().startswith("#")
    ]
    if not rows:
        raise EmgFileError(f"{name}: no header row; expected e.g. 'time_s,ham,rf'")
    header_line, header = rows[0]
    columns = [field.strip() for field in header.split(",")]
    if columns[0].lower() not in ("time", "time_s"):
        raise EmgFileError(
            f"{name}, line {header_line}: the first column must be 'time' or 'time_s' "
            f"(seconds), got {columns[0]!r}"
        )
    if len(columns) < 2 or any(not c for c in columns):
        raise EmgFileError(f"{name}, line {header_line}: need a time column and named channels")
    lowered = [c.lower() for c in columns]
    repeated = sorted({c for c in columns if lowered.count(c.lower()) > 1})
    if repeated:
        raise EmgFileError(f"{name}, line {header_line}: column(s) {', '.join(repeated)} repeated")
    if len(rows) < 3:
        raise EmgFileError(f"{name}: {len(rows) - 1} data row(s); need at least 2")
    data = np.empty((len(rows) - 1, len(columns)))
    for row, (number, line) in enumerate(rows[1:]):
        fields = line.split(",")
        if len(fields) != len(columns):
            raise EmgFileError(
                f"{name}, line {number}: {len(fields)} fields but {len(columns)} columns"
            )
        for col, field in enumerate(fields):
            try:
                value = float(field)
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise EmgFileError(
                    f"{name}, line {number}, column {columns[col]!r}: {field.strip()!r} is not "
                    "a finite number"
                )
            data[row, col] = value
    t = data[:, 0]
    steps = np.diff(t)
    if np.any(steps <= 0.0):
        bad = int(np.argmax(steps <= 0.0)) + 1
        raise EmgFileError(
            f"{name}, line {rows[bad + 1][0]}, column {columns[0]!r}: time {t[bad]:g} s does "
            f"not increase (previous {t[bad - 1]:g} s)"
        )
    step = float(np.median(steps))
    jitter = np.abs(steps - step) > SAMPLING_JITTER * step
    if np.any(jitter):
        bad = int(np.argmax(jitter)) + 1
        raise EmgFileError(
            f"{name}, line {rows[bad + 1][0]}, column {columns[0]!r}: time step "
            f"{steps[bad - 1]:g} s differs from the median {step:g} s by more than "
            f"{SAMPLING_JITTER:.0%}; EMG must be uniformly sampled"
        )
    fs = 1.0 / step
    if fs <= 2.0 * BANDPASS_HZ[1]:
        raise EmgFileError(
            f"{name}: sampled at {fs:g} Hz; the {BANDPASS_HZ[1]:g} Hz band edge needs more "
            f"than {2.0 * BANDPASS_HZ[1]:g} Hz"
        )
    return EmgRecording(
        time_s=t, samples=data[:, 1:], channels=tuple(columns[1:]), fs_hz=fs, source=name
    )
