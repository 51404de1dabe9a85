"""Measurements made from a simulation result: metrics, renders, image analysis, recordings."""
