"""The 3D viewer: the viser scene of the leg, the ankle target and the torque bars
(``scene``, ``looks``), the server that feeds it from the runtime (``viewer``) and the
gate that serves it behind the token (``gate``)."""
