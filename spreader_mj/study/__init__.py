"""Studies built on runs: the reference model, accuracy, calibration, run directories, sweeps."""
