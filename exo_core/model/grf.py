"""Vertical ground reaction force under the foot over the gait cycle, and its joint torques.

The stance profile is a sine series over the stance phase, fitted to the right foot's
vertical force in OpenSim's ``subject01_walk1_grf.mot`` (heel strike 0.617 s to toe-off
1.408 s), normalised by body weight (714.8 N, the trial's mean total vertical force over
the stride). Seven terms leave 0.024 BW RMS; the peaks are 1.08 and 1.0 BW. Stance lasts
62 % of the cycle (Perry and Burnfield, *Gait Analysis*, 2nd ed., 2010), starting at heel
strike, the gait reference's phase 0.
"""

import math

STANCE_FRACTION = 0.62
_STANCE_SINE_SERIES = (1.14118, -0.03337, 0.3188, -0.01402, -0.01172, -0.02485, -0.06376)


def vertical_grf_fraction(phase: float) -> float:
    """Vertical GRF as a fraction of body weight at gait ``phase`` in [0, 1); 0 in swing."""
    if not 0.0 <= phase < STANCE_FRACTION:
        return 0.0
    s = math.pi * phase / STANCE_FRACTION
    # sin((k + 1) s) by the recurrence sin((k + 1) s) = 2 cos(s) sin(k s) - sin((k - 1) s):
    # one sine and one cosine for the series (the compiled tick runs this every tick).
    two_cos = 2.0 * math.cos(s)
    previous, current = 0.0, math.sin(s)
    total = 0.0
    for k in range(len(_STANCE_SINE_SERIES)):  # indexed: compiled as well
        total += _STANCE_SINE_SERIES[k] * current
        previous, current = current, two_cos * current - previous
    return max(total, 0.0)


def grf_joint_torques(
    thigh_length_m: float, shank_length_m: float, theta1: float, theta2: float, force_n: float
) -> tuple[float, float]:
    """Generalised torques J^T F (Nm) of an upward vertical force ``force_n`` at the ankle.

    With the ankle at y = -L1 cos(theta1) - L2 cos(theta12), dy/dtheta1 = L1 sin(theta1) +
    L2 sin(theta12) and dy/dtheta2 = L2 sin(theta12).
    """
    shank = shank_length_m * math.sin(theta1 + theta2)
    return force_n * (thigh_length_m * math.sin(theta1) + shank), force_n * shank
