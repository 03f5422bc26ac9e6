"""Sagittal-plane kinematics of the two-link leg, and the one place the angle convention lives.

Angle convention (matches OpenSim, so ``.mot`` files load without sign changes):

- ``theta1`` is the hip angle, measured from the downward vertical, positive when the
  thigh swings forward (flexion). OpenSim: ``hip_flexion_r``.
- ``theta2`` is the knee angle relative to the thigh, negative in flexion.
  OpenSim: ``knee_angle_r``.
- ``theta12 = theta1 + theta2`` is the shank's angle from the downward vertical.

Coordinates: the hip is the origin, x points forward (walking direction), y points up.
A segment at angle ``phi`` from the downward vertical points along ``(sin phi, -cos phi)``.
All angles are in radians, lengths in metres.
"""

import math

import numpy as np


def knee_position(thigh_length_m: float, theta1: float) -> tuple[float, float]:
    """Knee position (x, y) relative to the hip, in metres."""
    return thigh_length_m * math.sin(theta1), -thigh_length_m * math.cos(theta1)


def ankle_position(
    thigh_length_m: float, shank_length_m: float, theta1: float, theta2: float
) -> tuple[float, float]:
    """Ankle position (x, y) relative to the hip, in metres (the visual-feedback target)."""
    theta12 = theta1 + theta2
    x = thigh_length_m * math.sin(theta1) + shank_length_m * math.sin(theta12)
    y = -thigh_length_m * math.cos(theta1) - shank_length_m * math.cos(theta12)
    return x, y


def ankle_positions(thigh_length_m: float, shank_length_m: float, theta: np.ndarray) -> np.ndarray:
    """Ankle positions for joint angles ``theta`` of shape (n, 2); returns (n, 2) in metres."""
    theta = np.asarray(theta, dtype=float)
    theta1 = theta[..., 0]
    theta12 = theta1 + theta[..., 1]
    x = thigh_length_m * np.sin(theta1) + shank_length_m * np.sin(theta12)
    y = -thigh_length_m * np.cos(theta1) - shank_length_m * np.cos(theta12)
    return np.stack([x, y], axis=-1)
