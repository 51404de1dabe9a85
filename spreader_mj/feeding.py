"""What is fed, when and where: parcels, their release schedule, and the pool's free slots.

A *parcel* is one simulated sphere standing for ``count`` real particles of its
size class. Parcels all carry the same mass, ``parcel_mass_kg``, and their size
class is drawn with the class's mass fraction as its probability, so the mass
fractions of the SPEC's table hold in the fed stream by construction (and the
number of real particles each parcel stands for follows from its size).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from . import frames
from .model import Pool, scene_sides
from .params import Config, ParameterError


def fed_discs(config: Config) -> tuple[int, ...]:
    """Discs fed directly at their inlets (none in the ``full`` scene: the hopper feeds)."""
    return () if config.run.scene in ("full", "particle") else scene_sides(config.run.scene)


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
    return density_kgpm3 * math.pi / 6.0 * np.asarray(diameter_m, float) ** 3


@dataclasses.dataclass(frozen=True)
class FeedPlan:
    """Every parcel to be fed, in release order.

    Attributes (length F):
      time_s: release time.
      disc: +1/-1, the disc whose inlet releases it.
      size_class: index into the SPEC size classes.
      pos_m: (F, 3) release position (world).
      vel_mps: (F, 3) release velocity (world).
      alt_pos_m: (F, K, 3) other points of the parcel's inlet patch, at the
        same height, tried in order when a blade or an earlier parcel sits on
        ``pos_m`` at release time (K = 0: none).
    """

    time_s: np.ndarray
    disc: np.ndarray
    size_class: np.ndarray
    pos_m: np.ndarray
    vel_mps: np.ndarray
    alt_pos_m: np.ndarray

    @property
    def size(self) -> int:
        return len(self.time_s)

    @classmethod
    def empty(cls) -> "FeedPlan":
        """A plan that feeds nothing (scenes fed some other way)."""
        return cls(np.zeros(0), np.zeros(0, int), np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)),
                   np.zeros((0, 0, 3)))


def _place_without_overlap(rng, t, radii, centre, radial, tangent, vel, spread, lift, attempts: int = 200):
    """Release points in the inlet patch that clear every parcel still near the inlet.

    Parcels released earlier have moved ``vel·Δt`` since; a new one is placed
    by rejection sampling so that it overlaps none of them (spawning overlapped
    spheres would start a contact deep inside the other sphere). Runs once,
    before stepping. ``lift`` (n, 3) moves each sphere's centre off the face
    by its radius.
    """
    n = len(t)
    pos = np.zeros((n, 3))
    speed = float(np.linalg.norm(vel)) if n else 0.0
    horizon = (2 * radii.max() + 0.002) / max(speed, 1e-3) if n else 0.0
    first = 0
    for i in range(n):
        while t[i] - t[first] > horizon:
            first += 1
        near = slice(first, i)
        earlier = pos[near] + vel * (t[i] - t[near])[:, None]
        for _ in range(attempts):
            du, dv = rng.uniform(-spread, spread, 2)
            p = centre + du * radial + dv * tangent + lift[i]
            if not len(earlier) or np.all(np.linalg.norm(earlier - p, axis=1) > radii[near] + radii[i] + 1e-4):
                break
        else:
            raise ParameterError(
                f"feed.feed_spread_m = {spread} is too small to release {1 / np.diff(t).mean():.0f} parcels/s "
                f"without overlap at feed.inlet_speed_mps = {speed}; widen it or release faster")
        pos[i] = p
    return pos


def release_times(config: Config, *, duration_s: float, rng: np.random.Generator) -> np.ndarray:
    """Release times on one inlet over ``[0, duration_s)``.

    Continuous feed: one parcel every 1/rate, each jittered uniformly within its
    interval (no clumping, no gaps). Pulsed feed: the same number of parcels,
    released in the first 20 % of each blade-passing period, so every blade
    receives a pulse.
    """
    rate = config.feed.parcels_per_second
    n = int(math.floor(duration_s * rate))
    t = (np.arange(n) + rng.random(n)) / rate
    if config.feed.pulsed:
        period = 2 * math.pi / (config.geometry.blades_per_disc * config.operation.speed_rpm * math.pi / 30)
        t = np.floor(t / period) * period + (t % period) * 0.2
    return t


RELEASE_ALTERNATIVES = 12
"""Other points of the patch planned per parcel, for releases that find their point blocked."""


def plan_feed(config: Config, *, duration_s: float, seed: int) -> FeedPlan:
    """Parcels released at each fed disc's inlet, sorted by time.

    Release points are spread uniformly over a square patch of half-width
    ``feed_spread_m`` in the disc plane around the feed point (φ_f, r_f),
    with a gap of ``inlet_gap_m`` between each sphere and the face; parcels
    move toward the face at ``inlet_speed_mps``. Each parcel also gets
    ``RELEASE_ALTERNATIVES`` other uniform points of its patch (``alt_pos_m``):
    the patch's point is random anyway, and drawing again keeps material
    flowing when a blade or earlier parcels sit on the planned one.
    """
    rng = np.random.default_rng(seed)
    alt_rng = np.random.default_rng(seed + 7919)
    g, f = config.geometry, config.feed
    tilt = math.radians(g.disc_tilt_deg)
    probs = class_probabilities(config)
    parts = []
    for side in fed_discs(config):
        t = release_times(config, duration_s=duration_s, rng=rng)
        n = len(t)
        axes = frames.disc_axes(side=side, tilt_rad=tilt)
        phi = math.radians(f.feed_phi_deg)
        radial = frames.face_direction(side=side, tilt_rad=tilt, phi_rad=phi)
        tangent = np.cross(axes[0], radial)
        centre = (frames.disc_centre(side=side, spacing_m=g.disc_spacing_m)
                  + radial * f.feed_radius_m + axes[0] * f.inlet_gap_m)
        vel = np.tile(-axes[0] * f.inlet_speed_mps, (n, 1))
        classes = rng.choice(len(probs), size=n, p=probs)
        radii = np.asarray(config.material.size_classes_mm)[classes] / 2000
        pos = _place_without_overlap(rng, t, radii, centre, radial, tangent, vel[0] if n else None,
                                     f.feed_spread_m, radii[:, None] * axes[0])
        du, dv = alt_rng.uniform(-f.feed_spread_m, f.feed_spread_m, (2, n, RELEASE_ALTERNATIVES, 1))
        alt = (centre + radii[:, None] * axes[0])[:, None, :] + du * radial + dv * tangent
        parts.append((t, np.full(n, side), classes, pos, vel, alt))
    if not parts:
        return FeedPlan.empty()
    t, disc, cls, pos, vel, alt = (np.concatenate(x) for x in zip(*parts))
    order = np.argsort(t, kind="stable")
    return FeedPlan(t[order], disc[order].astype(int), cls[order].astype(int), pos[order], vel[order], alt[order])


class PoolSlots:
    """Free-slot bookkeeping of a :class:`~spreader_mj.model.Pool`, per (disc, size class).

    ``take`` hands out a free slot of the requested kind (slots of disc 0 serve
    either disc); ``give`` returns slots. Running out raises
    :class:`PoolExhausted` rather than silently dropping or delaying feed.
    """

    def __init__(self, pool: Pool):
        self._key = list(zip(pool.disc.tolist(), pool.size_class.tolist()))
        self._free: dict[tuple[int, int], list[int]] = {}
        for slot in range(pool.size - 1, -1, -1):
            self._free.setdefault(self._key[slot], []).append(slot)

    def take(self, disc: int, size_class: int) -> int:
        free = self._free.get((disc, size_class)) or self._free.get((0, size_class))
        if not free:
            raise PoolExhausted(
                f"particle pool exhausted for disc {disc:+d}, size class {size_class}; "
                f"raise feed.pool_size or lower feed.parcels_per_second")
        return free.pop()

    def give(self, slots) -> None:
        for slot in np.atleast_1d(slots).tolist():
            self._free[self._key[slot]].append(slot)

    @property
    def free_count(self) -> int:
        return sum(len(v) for v in self._free.values())


class PoolExhausted(RuntimeError):
    """More parcels alive at once than the pool holds."""
