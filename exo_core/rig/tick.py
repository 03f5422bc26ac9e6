"""One tick of the rig, compiled: read, control, supervise, write, step.

The tick is ros2_control's read / update / write split with the safety layer in between::

    command = controller_stage(s)          # reads the sensor frame in s
    supervise(s, command)                  # checks, shapes, latches; output in s
    write: the drives' command is the supervisor's output
    plant_stage(s)                         # the subject, the leg and frame, the sensors

Every stage is one compiled function over the rig's state ``s`` (:mod:`exo_core.rig.layout`),
so nothing reaches the robot except through :func:`exo_core.rig.safety.supervise`, in every
tick. The rig (:class:`exo_core.rig.rig.Rig`) is one row of state; the batch rig
(:class:`exo_core.rig.batch.BatchRig`) runs the same :func:`tick` over many rows.
"""

import numba

from exo_core.rig.compiled import JIT
from exo_core.rig.controller import controller_stage
from exo_core.rig.layout import S
from exo_core.rig.plant import coast_stage, deactivate, plant_stage
from exo_core.rig.safety import predict_drives, supervise


@numba.njit(**JIT)
def tick(s, k, legs, noise):
    """One tick of ``k[K.DT]`` on the state ``s``."""
    u1, u2 = controller_stage(s, k, legs)
    supervise(s, k, u1, u2)
    if s[S.POWER_OFF] != 0.0 and s[S.DRIVES_ON] != 0.0:
        deactivate(s)
    s[S.CMD1], s[S.CMD2] = s[S.OUT1], s[S.OUT2]
    s[S.CMD_AGE] = 0.0
    plant_stage(s, k, legs, noise)


@numba.njit(**JIT)
def coast(s, k, legs, noise):
    """A tick the control loop missed: no controller, no fresh command (see
    :func:`exo_core.rig.plant.coast_stage`); the supervisor's drive prediction moves on."""
    coast_stage(s, k, legs, noise)
    if s[S.POWER_OFF] == 0.0:
        predict_drives(s, k)


@numba.njit(**JIT)
def tick_rows(states, k, legs, noises, first, end):
    """:func:`tick` for rows ``first`` to ``end - 1``. It holds no GIL, so threads may
    run disjoint rows at once."""
    for i in range(first, end):
        tick(states[i], k, legs[i], noises[i])
