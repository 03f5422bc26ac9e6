"""The scalar functions the compiled kernels call, compiled from the Python rig's source.

Both kernels (:mod:`exo_core.batch`, :mod:`exo_core.tick_kernel`) inline these, so the
compiled loops and the Python objects share one definition of the physics. numba caches
each kernel keyed on the kernel's own file: after editing a function compiled here,
delete ``exo_core/__pycache__/*.nb[ic]`` (the tests that hold each kernel to the Python
rig fail until then).
"""

import types

import numba
import numpy as np

from exo_core import controller, dynamics, grf, plant, safety

# A leg as the compiled functions read it: a numpy record with LegModel's field names
# (a LinkInertia fills the ones it has).
LEG_DTYPE = np.dtype(
    [
        (name, np.float64)
        for name in (
            "thigh_length_m",
            "shank_length_m",
            "x1",
            "y1",
            "x2",
            "y2",
            "j1",
            "j2",
            "r1",
            "r2",
            "body_mass_kg",
        )
    ]
)

JIT = {"cache": True, "nogil": True, "error_model": "numpy"}
_leaf = numba.njit(inline="always", **JIT)


def _leaf_calling(function, **compiled):
    """``function`` compiled, with the module functions it calls swapped for compiled ones."""
    globals_ = {**function.__globals__, **compiled}
    return _leaf(types.FunctionType(function.__code__, globals_, function.__name__))


gravity = _leaf(dynamics.gravity_scalar)
strip_integrals = _leaf(dynamics._strip_integrals)
passive_drag = _leaf_calling(dynamics.passive_drag_scalar, _strip_integrals=strip_integrals)
accelerations = _leaf(plant._accelerations)
stance_fraction = _leaf(grf.vertical_grf_fraction)
grf_torques = _leaf(grf.grf_joint_torques)
leg_accelerations = _leaf_calling(
    plant.leg_accelerations,
    gravity_scalar=gravity,
    grf_joint_torques=grf_torques,
    _accelerations=accelerations,
)
frame_accelerations = _leaf_calling(
    plant.frame_accelerations, gravity_scalar=gravity, _accelerations=accelerations
)
soft_limit = _leaf(controller.soft_limit)
smoothstep = _leaf(controller.smoothstep)
shape_active = _leaf(safety._shape_active)
frame_compensation = _leaf_calling(controller.frame_compensation, gravity_scalar=gravity)
