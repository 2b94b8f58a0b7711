"""Rectified flow (training target, Euler sampler) and the joins of a new chunk to the executing one (FCI, hard, RTC)."""
