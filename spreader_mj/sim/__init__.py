"""Simulation: feeding, the stepping core, flight, the hopper run, and the events table they fill."""
