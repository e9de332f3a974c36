"""Classical baselines: multilateration, range-only graph optimization (GO), anchor calibration."""
