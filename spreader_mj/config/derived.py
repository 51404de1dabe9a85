"""Quantities that follow from the parameters alone (no model, no simulation).

*Parcel*: one simulated sphere standing for ``parcel_mass_kg`` of real
material (SPEC §5: the stream may be represented by fewer, heavier-counted
parcels).
"""

from __future__ import annotations

import math

import numpy as np

from spreader_mj.config.params import Config

def disc_feed_rate_kgps(config: Config) -> float:
    """Mass rate onto one disc: ``feed.feed_rate_kgps`` is both discs together."""
    return config.feed.feed_rate_kgps / 2.0


def parcel_mass_kg(config: Config) -> float:
    """Real mass each parcel stands for."""
    return disc_feed_rate_kgps(config) / config.feed.parcels_per_second


def class_probabilities(config: Config) -> np.ndarray:
    f = np.asarray(config.material.mass_fractions, float)
    return f / f.sum()


def sphere_mass_kg(diameter_m, density_kgpm3: float):
    # d*d*d, not d**3: numpy's power has CPU-specific SIMD paths that differ in
    # the last bit between machines, and the golden run compares bits.
    d = np.asarray(diameter_m, float)
    return density_kgpm3 * math.pi / 6.0 * (d * d * d)


def inlet_velocity_mps(config: Config, *, side: int) -> np.ndarray:
    """Release velocity of disc ``side``'s patch inlet in world axes, shape (3,).

    ``feed.inlet_velocity_mps`` is the +x disc's; the -x disc's inlet is its
    mirror image through x = 0 (as the two discs' axes are), so x changes sign.
    """
    vx, vy, vz = config.feed.inlet_velocity_mps
    return np.array([side * vx, vy, vz], float)


def spreading_start_s(config: Config) -> float:
    """When material starts reaching the discs (s): at once, or, in scene ``full``, when the
    hopper's baffle opens. The feeders' ``spreading_start_s`` read it from here; the steady
    window and the long exposure, which are fixed before any feeder exists, too."""
    return config.hopper.baffle_open_time_s if config.run.scene == "full" else 0.0
