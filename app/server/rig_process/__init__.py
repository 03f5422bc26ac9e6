"""The rig in its own real-time process: shared memory, the loop, and the server's side.

``shared`` is the memory both processes map, ``child`` the process and its 1 kHz loop,
``host`` what the server holds of it, ``realtime`` the scheduling the rig asks for.
"""
