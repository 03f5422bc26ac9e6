"""The paper's physics: worlds and their intensity, the leg, Eqs. 2 and 9-18, the
reference gait and the ground reaction, motion files. Imports nothing of the rig or the
studies (docs/architecture.md, "Layers")."""
