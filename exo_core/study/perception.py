"""The virtual subject's judgement in a blind test: which world does this feel like?

Familiarization gives the subject one unblinded exposure to each world; it keeps a
template of what each felt like, the muscle torque profile over the gait cycle
(hip and knee, (101, 2), Nm). In a blinded trial it perceives the current profile
through noise that follows Weber's law,

    perceived = profile + sigma * z,   sigma = max(weber_fraction * |profile|, floor_nm),

with z independent standard normal per phase point and joint, and names the world
whose template makes the perceived profile most likely under the same noise model
(Gaussian likelihood, sigma evaluated at each template). Nothing is tuned to any
confusion pattern: the two parameters come from discrimination data, read with the
convention that a just-noticeable difference (JND) moves the percept by one noise SD
(d' = 1):

- ``weber_fraction`` = 0.07: force JNDs of about 7 %, for forces matched with the
  elbow flexors (Jones LA 1989, "Matching forces: constant errors and differential
  thresholds", Perception 18(5):681-687) and squeezed between the fingers (Pang XD,
  Tan HZ, Durlach NI 1991, "Manual discrimination of force using active finger
  motion", Percept. Psychophys. 49(6):531-540), who note it agrees with results from
  other muscle systems. Torque itself has a JND of 12.7 % at 60 mNm (thumb and index
  finger turning a shaft; Jandura L, Srinivasan MA 1994, ASME DSC 55-1:369-375), a
  coarser alternative.
- ``floor_nm`` = 0.8 Nm: the largest JND of a torque applied to a moving joint, 0.799
  Nm at the elbow flexing at 213 deg/s (Kim H, Asbeck AT 2021, "Just noticeable
  differences for elbow joint torque feedback", Sci. Rep. 11, doi:10.1038/s41598-021-
  02630-3); below it Weber's law no longer shrinks the noise.

Everything is vectorized over a leading batch axis (trials, subjects), and every draw
comes from the seeded generator the perceiver holds.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from exo_core.errors import ParameterError, check_number

DEFAULT_WEBER_FRACTION = 0.07
DEFAULT_FLOOR_NM = 0.8


def _generator(rng: np.random.Generator | int) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, int) and not isinstance(rng, bool) and rng >= 0:
        return np.random.default_rng(rng)
    raise ParameterError("rng", f"must be a numpy Generator or a seed >= 0, got {rng!r}")


def _check_noise(weber_fraction: float, floor_nm: float) -> tuple[float, float]:
    return (
        check_number("weber_fraction", weber_fraction, 0.0, 1.0),
        check_number("floor_nm", floor_nm, 0.0, unit="Nm", open_low=True),
    )


def noise_sd(profile, weber_fraction: float, floor_nm: float) -> np.ndarray:
    """Perceptual noise SD (Nm) at each point of ``profile`` (Nm): Weber's law with a floor."""
    return np.maximum(weber_fraction * np.abs(np.asarray(profile, dtype=float)), floor_nm)


class Perceiver:
    """A virtual subject that names the world it feels from remembered templates.

    Parameters
    ----------
    templates : mapping of str to array_like
        World slug to the remembered muscle-torque profile, (101, 2) Nm (any (points,
        joints) shape works, the same for every world). A leading batch axis, (batch,
        points, joints), gives each trial its own templates (one subject per trial).
    weber_fraction, floor_nm : float
        Noise SD as a fraction of the signal, and its floor in Nm (module docstring).
    rng : numpy.random.Generator or int
        Source of every perceptual draw; a seed makes the judgements reproducible.
    """

    def __init__(
        self,
        templates: Mapping[str, object],
        weber_fraction: float = DEFAULT_WEBER_FRACTION,
        floor_nm: float = DEFAULT_FLOOR_NM,
        *,
        rng: np.random.Generator | int,
    ):
        if not isinstance(templates, Mapping) or len(templates) < 2:
            raise ParameterError("templates", "needs a mapping of at least 2 worlds to profiles")
        labels = tuple(templates)
        for label in labels:
            if not isinstance(label, str) or not label:
                raise ParameterError(
                    "templates", f"world names must be non-empty strings: {label!r}"
                )
        arrays = [np.asarray(templates[label], dtype=float) for label in labels]
        shapes = {a.shape for a in arrays}
        if len(shapes) != 1 or arrays[0].ndim not in (2, 3) or arrays[0].size == 0:
            raise ParameterError(
                "templates",
                f"every profile must share one (points, joints) or (batch, points, joints) "
                f"shape; got {sorted(shapes)}",
            )
        stacked = np.stack(arrays, axis=-3)  # (..., worlds, points, joints)
        if not np.all(np.isfinite(stacked)):
            raise ParameterError("templates", "profiles must be finite")
        self.weber_fraction, self.floor_nm = _check_noise(weber_fraction, floor_nm)
        self.labels = labels
        self._templates = stacked
        self._rng = _generator(rng)
        sd = noise_sd(stacked, self.weber_fraction, self.floor_nm)
        flat = (*stacked.shape[:-2], -1)
        self._weight = (1.0 / (sd * sd)).reshape(flat)  # (..., worlds, points * joints)
        self._mean = stacked.reshape(flat)
        quadratic = 0.5 * np.sum(self._mean * self._mean * self._weight, axis=-1)
        self._offset = quadratic + np.sum(np.log(sd), axis=(-2, -1))

    @classmethod
    def familiarize(
        cls,
        profiles: Mapping[str, object],
        weber_fraction: float = DEFAULT_WEBER_FRACTION,
        floor_nm: float = DEFAULT_FLOOR_NM,
        *,
        rng: np.random.Generator | int,
    ) -> Perceiver:
        """A perceiver whose templates are one noisy perception of each world's profile.

        The unblinded exposure of the protocol: the subject remembers what it perceived,
        not the true torque. ``profiles`` is shaped like ``templates`` of the constructor.
        """
        weber, floor = _check_noise(weber_fraction, floor_nm)
        generator = _generator(rng)
        if not isinstance(profiles, Mapping):
            raise ParameterError("profiles", "must map world names to torque profiles")
        remembered = {}
        for label, profile in profiles.items():
            p = np.asarray(profile, dtype=float)
            remembered[label] = p + noise_sd(p, weber, floor) * generator.standard_normal(p.shape)
        return cls(remembered, weber, floor, rng=generator)

    @property
    def templates(self) -> np.ndarray:
        """Remembered profiles, (..., worlds, points, joints) in Nm, in ``labels`` order."""
        return self._templates

    def _profiles(self, profiles) -> np.ndarray:
        p = np.asarray(profiles, dtype=float)
        points = self._templates.shape[-2:]
        if p.ndim != 3 or p.shape[1:] != points:
            raise ParameterError(
                "profiles", f"must have shape (batch, {points[0]}, {points[1]}), got {p.shape}"
            )
        if self._templates.ndim == 4 and p.shape[0] != self._templates.shape[0]:
            raise ParameterError(
                "profiles",
                f"has {p.shape[0]} trials but the templates hold {self._templates.shape[0]}",
            )
        if not np.all(np.isfinite(p)):
            raise ParameterError("profiles", "must be finite")
        return p

    def perceive(self, profiles) -> np.ndarray:
        """The felt profiles: ``profiles`` (batch, points, joints) Nm plus Weber noise."""
        p = self._profiles(profiles)
        return p + noise_sd(p, self.weber_fraction, self.floor_nm) * self._rng.standard_normal(
            p.shape
        )

    def log_likelihood(self, perceived) -> np.ndarray:
        """Log-likelihood (batch, worlds) of perceived profiles under each template.

        Up to a constant shared by all worlds: ``-sum((y - T)^2 / (2 sigma_T^2) + log
        sigma_T)`` over points and joints, with ``sigma_T`` the noise SD at template ``T``.
        """
        p = self._profiles(perceived)
        y = p.reshape(p.shape[0], -1)
        if self._templates.ndim == 3:
            quadratic = 0.5 * (y * y) @ self._weight.T - y @ (self._mean * self._weight).T
        else:
            quadratic = np.einsum("bd,bkd->bk", 0.5 * y * y, self._weight) - np.einsum(
                "bd,bkd->bk", y, self._mean * self._weight
            )
        return -(quadratic + self._offset)

    def judge(self, profiles) -> np.ndarray:
        """Index into ``labels`` (batch,) of the world each felt profile is judged to be.

        ``profiles`` (batch, points, joints) are the true torque profiles of the worlds
        being rendered; each is perceived once, with fresh noise, then judged.
        """
        return np.argmax(self.log_likelihood(self.perceive(profiles)), axis=1)

    def judge_labels(self, profiles) -> list[str]:
        """:meth:`judge` as world names."""
        return [self.labels[i] for i in self.judge(profiles)]
