"""The scalar functions the compiled kernels call, compiled from the Python rig's source.

Both kernels (:mod:`exo_core.batch`, :mod:`exo_core.tick_kernel`) inline these, so the
compiled loops and the Python objects share one definition of the physics.

numba keys a cached kernel on its own file alone, so an edit to a function it inlines
from another file would go on running the old machine code. Every cached function here
is keyed on all of ``exo_core``'s sources instead (:class:`PackageStampLocator`): any
edit to the package recompiles what was compiled from it.
"""

import hashlib
import os
import types
from pathlib import Path

import numba
import numpy as np
from numba.core import caching

from exo_core import controller, dynamics, grf, plant, safety

_PACKAGE = Path(__file__).resolve().parent


def package_stamp() -> str:
    """A digest of every source file of ``exo_core``: what the kernels compile from."""
    digest = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        digest.update(path.relative_to(_PACKAGE).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


class PackageStampLocator(caching.InTreeCacheLocator):
    """numba's in-tree cache (``__pycache__`` beside the source), with the function's
    freshness stamped by its own file and by all of ``exo_core``'s sources."""

    _stamp = package_stamp()

    def get_source_stamp(self):
        return (super().get_source_stamp(), self._stamp)


# The locator numba consults for every cached function from here on (an environment
# variable set by hand wins); the rig process's heartbeat is cached this way too.
if not os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES"):
    numba.config.CACHE_LOCATOR_CLASSES = f"{__name__}.PackageStampLocator"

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
