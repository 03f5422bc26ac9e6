"""The server: the FastAPI app (``main``), its REST routes (``api``), the runtime that owns
the rig process (``runtime``, ``rig_process``), the blind-trial service, storage
(``persistence``), the blinding boundary (``redaction``) and recordings."""
