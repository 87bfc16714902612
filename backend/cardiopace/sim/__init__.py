"""Virtual subjects and sensor waveforms for simulation, tests and demos."""
