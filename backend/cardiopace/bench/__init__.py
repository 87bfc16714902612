"""Benchmarks of the science core, the closed loop and the service."""
