"""The studies on the model and the rig: the paper's tables and figures, calibration,
closed-loop runs, muscles and EMG, perception, blind-test statistics and the simulated
campaign (docs/architecture.md, "Layers")."""
