"""The science core: pure functions and small state objects, no I/O, no clock.

Every method of the thesis (HR from R-R pulses, ER from an accelerometer, respiratory
rate, ARX identification, Kalman-filter RLS, mixed-sensitivity H-infinity design,
physiology formulas, performance measures) lives in a module of its own here.
"""
