"""Physics, control and analysis for rendering virtual worlds on a hip-knee exoskeleton.

Three layers, each importing only the ones before it: ``model`` (the paper's physics),
``rig`` (controller, supervisor, simulated robot, the compiled tick), ``study`` (tables,
figures, perception, blind tests, the campaign). Pure numpy/scipy/numba: no web or
database code lives here (see ``app`` for those). Angle conventions are defined once,
in :mod:`exo_core.model.kinematics`.
"""
