"""Calibration: identify a subject's leg on the robot before rendering, as the paper did.

:mod:`~exo_core.calibration.protocol` is the routine the robot runs (postures held
under the safety supervisor, a slow swing); :mod:`~exo_core.calibration.identify` fits
the leg's parameters to what its sensors measured. :func:`calibrate` runs both on a
simulated rig.
"""

from exo_core.calibration.identify import CalibrationRefused, Identification, identify
from exo_core.calibration.protocol import CalibrationRun, Phase
from exo_core.rig.rig import Rig

__all__ = ["CalibrationRefused", "CalibrationRun", "Identification", "calibrate", "identify_run"]

SETTLE_S = 0.5  # standing still before the routine starts


def identify_run(run: CalibrationRun) -> Identification:
    """Identify from a finished run on its rig (CalibrationRefused if not to be used)."""
    rig = run.rig
    controller = rig.config.controller
    return identify(
        run.collected(),
        rig.estimated_leg,
        (controller.cuff_stiffness_hip_nm_rad, controller.cuff_stiffness_knee_nm_rad),
        rig.controller.links,
    )


def calibrate(rig: Rig, push_nm: tuple[float, float] = (0.0, 0.0)) -> Identification:
    """Run the routine on ``rig`` (a simulated subject standing, drives off) and identify.

    ``push_nm``: a subject who does not relax keeps pushing with this (Nm). Raises
    CalibrationRefused for a fit not to be used, RuntimeError if the routine aborted.
    """
    for _ in range(round(SETTLE_S / rig.dt_s)):
        rig.tick()
    run = CalibrationRun(rig)
    run.start()
    rig.robot.subject.push(*push_nm)
    while run.phase is Phase.RUNNING:
        rig.tick()
        run.step()
    rig.robot.subject.push(0.0, 0.0)
    if run.phase is Phase.ABORTED:
        raise RuntimeError(f"calibration aborted: {run.why}")
    return identify_run(run)
