"""What is fed, when and where: parcels, their release schedule, and the feeder protocol.

A *parcel* is one simulated sphere standing for ``count`` real particles of its
size class. Parcels all carry the same mass, ``parcel_mass_kg``, and their size
class is drawn with the class's mass fraction as its probability, so the mass
fractions of the SPEC's table hold in the fed stream by construction (and the
number of real particles each parcel stands for follows from its size).

A *feeder* (:class:`Feeder`) is whatever feeds a run's unit: the inlets' plan
(:class:`FeedPlan`, from :func:`plan_feed`) or the full machine's hopper
(:class:`~spreader_mj.sim.hopper.HopperRun`). It gives the event table, the
parcels the stepper releases itself, hooks itself into the stepper, and says
what it adds to a run directory (:class:`FeedOutputs`).

The plan's random numbers come from one *stream* per disc and purpose
(:func:`feed_streams`: release times, size classes, release points, other
release points), each drawn parcel by parcel in release order. A run's first
seconds therefore do not depend on how long it runs: a 2 s and a 4 s run of
one seed feed the same parcels for their first 2 s, and the ``single`` scene's
disc is fed as the ``dual`` scene's ``disc_px``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Protocol

import numpy as np

from spreader_mj.machine import frames
from spreader_mj.config.landings import LandingSet
from spreader_mj.machine.model import scene_sides
from spreader_mj.config.derived import class_probabilities, inlet_velocity_mps, parcel_mass_kg, sphere_mass_kg
from spreader_mj.config.params import Config, ParameterError, inlet_landing_set
from spreader_mj.sim import events as ev


def fed_discs(config: Config) -> tuple[int, ...]:
    """Discs fed directly at their inlets (none in the ``full`` scene: the hopper feeds)."""
    return () if config.run.scene in ("full", "particle") else scene_sides(config.run.scene)


@dataclasses.dataclass(frozen=True)
class FeedPlan:
    """Every parcel to be fed, in release order.

    Attributes (length F):
      time_s: release time.
      disc: +1/-1, the disc whose inlet releases it.
      size_class: index into the SPEC size classes.
      pos_m: (F, 3) release position (world).
      vel_mps: (F, 3) release velocity (world).
      alt_pos_m: (F, K, 3) other release points of the parcel's inlet, tried
        in order (with ``vel_mps``) when a blade or an earlier parcel sits on
        ``pos_m`` at release time (K = 0: none): other points of the square
        patch at the same height, or other resampled positions of a landing set.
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

    # -- the Feeder protocol: the stepper releases the plan itself ------------

    spreading_start_s = 0.0
    """The inlets feed the discs from the start."""

    def releases(self) -> "FeedPlan":
        return self

    def event_table(self, config: Config) -> ev.Events:
        """One row per planned parcel: its disc, diameter, mass and particle count, nothing happened yet."""
        events = ev.Events.allocate(self.size)
        events.disc[:] = self.disc
        events.diameter_m[:] = np.asarray(config.material.size_classes_mm)[self.size_class] / 1000
        events.mass_kg[:] = parcel_mass_kg(config)
        events.count[:] = events.mass_kg / sphere_mass_kg(events.diameter_m, config.material.particle_density_kgpm3)
        return events

    def start(self, stepper) -> None:
        """Nothing to hook in: the stepper releases the plan."""

    def outputs(self) -> "FeedOutputs":
        return FeedOutputs()


@dataclasses.dataclass(frozen=True)
class FeedOutputs:
    """What a feeder adds to a run directory (:mod:`spreader_mj.study.jobs`).

    Attributes:
      json_files: file name -> JSON-ready document.
      landing_files: file name -> :class:`~spreader_mj.config.landings.LandingSet`.
      summary: entries added to summary.json.
    """

    json_files: dict = dataclasses.field(default_factory=dict)
    landing_files: dict = dataclasses.field(default_factory=dict)
    summary: dict = dataclasses.field(default_factory=dict)


class Feeder(Protocol):
    """What feeds one run's unit (:func:`spreader_mj.sim.feeders.feeder_for` picks one per scene).
    :func:`spreader_mj.sim.simulation.simulate` asks it for the event table and the releases,
    builds the :class:`~spreader_mj.sim.stepping.Stepper` and calls :meth:`start`; the run's
    writer asks for :meth:`outputs` after the run."""

    spreading_start_s: float
    """When material starts reaching the discs (s): the study's photograph is timed from it."""

    def releases(self) -> FeedPlan:
        """Parcels the stepper releases itself at their planned times (may be empty)."""

    def event_table(self, config: Config) -> ev.Events:
        """The run's event table: one row per parcel the feeder may feed, rows 0 … F-1 those of
        :meth:`releases`, with diameters, masses and counts set."""

    def start(self, stepper) -> None:
        """Called once before stepping with the run's stepper (to add round hooks)."""

    def outputs(self) -> FeedOutputs:
        """What the feeder measured, for the run directory."""


def _place_without_overlap(t, candidate, *, horizon_s: float, failure: str, attempts: int = 200):
    """Release states that clear every parcel still near the inlet.

    ``candidate(i)`` draws a release state ``(position (3,), velocity (3,),
    radius)`` for parcel ``i`` (released at ``t[i]``); parcels released
    earlier, up to ``horizon_s`` before (after that they have left every
    release point), have moved ``vel·Δt`` since, and a new one is drawn again
    (up to ``attempts`` times, else :class:`ParameterError` with ``failure``)
    until it overlaps none of them: spawning overlapped spheres would start a
    contact deep inside the other sphere. Runs once, before stepping. Returns
    (pos (n, 3), vel (n, 3), radius (n,)).
    """
    n = len(t)
    pos, vel, radii = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
    first = 0
    for i in range(n):
        while t[i] - t[first] > horizon_s:
            first += 1
        near = slice(first, i)
        earlier = pos[near] + vel[near] * (t[i] - t[near])[:, None]
        for _ in range(attempts):
            p, v, r = candidate(i)
            if not len(earlier) or np.all(np.linalg.norm(earlier - p, axis=1) > radii[near] + r + 1e-4):
                break
        else:
            raise ParameterError(failure)
        pos[i], vel[i], radii[i] = p, v, r
    return pos, vel, radii


def release_times(config: Config, *, duration_s: float, rng: np.random.Generator) -> np.ndarray:
    """Release times on one inlet over ``[0, duration_s)``.

    Continuous feed: one parcel every 1/rate, each jittered uniformly within its
    interval (no clumping, no gaps). Pulsed feed: the same parcels gathered
    into one pulse per blade passing, released over the first ``pulse_duty``
    of the period from the moment the last blade has turned
    ``pulse_blade_phase_deg`` past the feed point φ_f (blade k stands at
    φ = 2πk/B at t = 0, and φ decreases at ω), so every blade receives a pulse
    at the same phase; parcels a pulse would push past ``duration_s`` are not fed.
    A pulse gathers the parcels of a whole period, so a pulsed run feeds
    rate × ``duration_s`` parcels give or take the one pulse its end cuts.
    Returns the times (n,), increasing for a continuous feed; a run of ``d``
    seconds gets the first releases of any longer run of the same stream.
    """
    f = config.feed
    rate = f.parcels_per_second
    blades, omega = config.geometry.blades_per_disc, config.operation.omega_radps
    period = 2 * math.pi / (blades * omega)
    # A pulse gathers parcels from up to a period later, so the continuous times are drawn a period
    # past the end. Every interval that starts before that horizon is drawn and the times cut at it:
    # a longer run's first releases are then this run's, the last partial interval included.
    horizon = duration_s + (period if f.pulsed else 0.0)
    n = int(math.ceil(horizon * rate))
    t = (np.arange(n) + rng.random(n)) / rate
    t = t[t < horizon]
    if f.pulsed:
        spacing = 2 * math.pi / blades
        # last blade δ past φ_f: 2πk/B − ωt ≡ φ_f − δ (mod 2π/B)
        start = ((math.radians(f.pulse_blade_phase_deg) - math.radians(f.feed_phi_deg)) % spacing) / omega
        t = start + np.floor(t / period) * period + (t % period) * f.pulse_duty
        t = t[t < duration_s]
    return t


RELEASE_ALTERNATIVES = 12
"""Other release points planned per parcel, for releases that find their point blocked."""

STREAMS = ("times", "classes", "points", "alternatives")
"""The purposes of a disc's random streams (:func:`feed_streams`)."""


def feed_streams(seed: int, *, side: int) -> dict[str, np.random.Generator]:
    """Disc ``side``'s independent random streams, one per purpose in :data:`STREAMS`.

    Each is seeded by (``seed``, purpose, disc), so what one purpose draws, or
    how many parcels a longer run adds, never shifts another's numbers.
    """
    disc = 0 if side == 1 else 1
    return {name: np.random.default_rng([seed, k, disc]) for k, name in enumerate(STREAMS)}


def plan_feed(config: Config, *, duration_s: float, seed: int) -> FeedPlan:
    """Parcels released at each fed disc's inlet, sorted by time.

    The inlet is the square patch (:func:`_patch_inlet`) or, with
    ``feed.landings_file``, a measured landing set: resampled at
    :func:`release_times` (:func:`_resampled_inlet`, timing "steady") or
    replayed at its measured times (:func:`_replayed_inlet`, "measured").
    With a landing set t = 0 is the measured run's spreading start (the
    baffle's opening), so the steady inlet starts releasing when the first
    measured parcel arrived: the material's fall from the hopper delays the
    stream, and the fan at the snapshot depends on how long it has run.
    """
    f = config.feed
    landings = inlet_landing_set(config)
    parts = []
    for side in fed_discs(config):
        streams = feed_streams(seed, side=side)
        if landings is not None and f.landings_timing == "measured":
            parts.append(_replayed_inlet(config, landings.for_disc(side), side=side, duration_s=duration_s,
                                         streams=streams))
            continue
        onset = float(max(landings.time_s.min(), 0.0)) if landings is not None else 0.0
        t = onset + release_times(config, duration_s=max(duration_s - onset, 0.0), rng=streams["times"])
        if landings is None:
            parts.append(_patch_inlet(config, side=side, t=t, streams=streams))
        else:
            parts.append(_resampled_inlet(config, landings.steady().for_disc(side), side=side, t=t,
                                          streams=streams))
    if not parts:
        return FeedPlan.empty()
    t, disc, cls, pos, vel, alt = (np.concatenate(x) for x in zip(*parts))
    order = np.argsort(t, kind="stable")
    return FeedPlan(t[order], disc[order].astype(int), cls[order].astype(int), pos[order], vel[order], alt[order])


MAX_STREAM_FILL = 0.12
"""Largest share of the release box that the released spheres may fill (:func:`_stream_fill`)
for random release points to clear each other: above it the inlet is refused before any
placement. Measured with mono 5 mm spheres at 1000 parcels/s falling vertically through a
box of half-width 7.5 mm, 2 s of feed, speeds 0.3-2.4 m/s: placement succeeded at fills up to
0.18 in boxes 15 and 30 mm high and failed from 0.196; in the plane patch (height 0) it
succeeded at 0.131 and failed from 0.157 (docs/parameters.md)."""


def _patch_inlet(config: Config, *, side: int, t: np.ndarray, streams: dict) -> tuple:
    """One disc's releases from the patch's release box: (t, disc, size class, pos, vel, alt_pos), length n.

    Release points are spread uniformly over a box around the feed point
    (φ_f, r_f): a square of half-width ``feed_spread_m`` in the disc plane,
    at heights above the face from ``inlet_gap_m`` (gap between sphere and
    face) to ``inlet_gap_m + inlet_height_m`` (height 0: the plane patch).
    Parcels move at ``inlet_velocity_mps`` (world, mirrored on the −x disc:
    :func:`~spreader_mj.config.derived.inlet_velocity_mps`); size classes are
    drawn by mass fraction. Each parcel also gets ``RELEASE_ALTERNATIVES``
    other uniform points of its box (``alt_pos_m``): the box's point is random
    anyway, and drawing again keeps material flowing when a blade or earlier
    parcels sit on the planned one.
    """
    f = config.feed
    probs = class_probabilities(config)
    n = len(t)
    box = _release_box(config, side=side)
    vel = inlet_velocity_mps(config, side=side)
    classes = streams["classes"].choice(len(probs), size=n, p=probs)
    radii = np.asarray(config.material.size_classes_mm)[classes] / 2000
    fill = _stream_fill(config, box, vel, mean_volume_m3=float(np.mean(4 / 3 * math.pi * radii ** 3))) if n else 0.0
    speed = float(np.linalg.norm(vel))
    failure = (f"feed.inlet_velocity_mps = ({', '.join(f'{v:g}' for v in f.inlet_velocity_mps)}) "
               f"(|v| = {speed:.3g} m/s) through the release box of feed.feed_spread_m = {f.feed_spread_m:g}, "
               f"feed.inlet_height_m = {f.inlet_height_m:g} cannot release {f.parcels_per_second:g} parcels/s "
               f"without overlap: the stream would fill {fill:.2f} of the box's cross-section; allowed: at most "
               f"{MAX_STREAM_FILL:g}, i.e. |feed.inlet_velocity_mps| >= {speed * fill / MAX_STREAM_FILL:.3g} m/s "
               f"in this box, or a wider box (feed.feed_spread_m, feed.inlet_height_m)")
    if fill > MAX_STREAM_FILL:
        raise ParameterError(failure)

    def candidate(i):
        return box.draw(streams["points"], radii[i]), vel, radii[i]

    # a parcel has left every release point once it has crossed the box and the largest diameter along
    # vel (the largest class, not the largest drawn: a longer run must not widen its first parcels' checks)
    largest_radius = max(config.material.size_classes_mm) / 2000
    horizon = (box.extent_along(vel) + 2 * largest_radius + 0.002) / max(speed, 1e-3)
    pos, vels, _ = _place_without_overlap(t, candidate, horizon_s=horizon, failure=failure)
    alt = box.draw(streams["alternatives"], radii[:, None], (n, RELEASE_ALTERNATIVES))
    return t, np.full(n, side), classes, pos, vels, alt


@dataclasses.dataclass(frozen=True)
class _Box:
    """The release box of one disc's patch (world, m): a square of half-width ``half_width``
    around ``centre`` (3,) spanned by the unit vectors ``radial`` and ``tangent`` (3,) in the disc
    plane, ``inlet_gap_m`` off the face, extended ``height`` along the face normal ``normal``
    (x′, 3,); height 0 is the plane patch. Points are sphere surfaces nearest the face."""

    centre: np.ndarray
    radial: np.ndarray
    tangent: np.ndarray
    normal: np.ndarray
    half_width: float
    height: float

    @property
    def axes(self) -> np.ndarray:
        return np.array([self.radial, self.tangent, self.normal])

    @property
    def lengths(self) -> np.ndarray:
        return np.array([2 * self.half_width, 2 * self.half_width, self.height])

    def draw(self, rng, radius, shape: tuple = ()) -> np.ndarray:
        """Uniform centres of spheres of ``radius`` (broadcast against ``shape``) in the box, (*shape, 3).

        Each point takes its own three numbers from ``rng`` (the plane patch uses two), point
        after point, so the first points of a larger draw are those of a smaller one.
        """
        u = rng.random((*shape, 3 if self.height > 0 else 2))
        du, dv = (2 * u[..., 0:1] - 1) * self.half_width, (2 * u[..., 1:2] - 1) * self.half_width
        points = self.centre + np.asarray(radius)[..., None] * self.normal + du * self.radial + dv * self.tangent
        if self.height > 0:
            points = points + u[..., 2:3] * self.height * self.normal
        return points

    def extent_along(self, vel: np.ndarray) -> float:
        """Length of the box's shadow along ``vel`` (m)."""
        speed = float(np.linalg.norm(vel))
        return float(self.lengths @ np.abs(self.axes @ vel) / speed) if speed > 0 else 0.0

    def cross_section_m2(self, direction: np.ndarray, *, margin_m: float) -> float:
        """Area of the box, grown by ``margin_m`` on every side, seen along unit vector ``direction``."""
        grown = self.lengths + 2 * margin_m
        # a box's shadow: each pair of faces' area times its normal's component along the direction
        return float(sum(grown[(k + 1) % 3] * grown[(k + 2) % 3] * abs(self.axes[k] @ direction) for k in range(3)))


def _release_box(config: Config, *, side: int) -> _Box:
    """Disc ``side``'s release box for sphere surfaces (a sphere's centre lies its radius further out along x′)."""
    g, f = config.geometry, config.feed
    tilt = math.radians(g.disc_tilt_deg)
    axes = frames.disc_axes(side=side, tilt_rad=tilt)
    radial = frames.face_direction(side=side, tilt_rad=tilt, phi_rad=math.radians(f.feed_phi_deg))
    tangent = np.cross(axes[0], radial)
    centre = (frames.disc_centre(side=side, spacing_m=g.disc_spacing_m)
              + radial * f.feed_radius_m + axes[0] * f.inlet_gap_m)
    return _Box(centre, radial, tangent, axes[0], f.feed_spread_m, f.inlet_height_m)


def _stream_fill(config: Config, box: _Box, vel: np.ndarray, *, mean_volume_m3: float) -> float:
    """Share of the release box that the released spheres fill.

    At ``parcels_per_second`` spheres of mean volume V crossing the box at
    |v|, the stream's solids fraction is rate·V / (A·|v|), A the box's
    cross-section seen along the velocity, grown by a sphere radius on every
    side (a sphere's centre anywhere in the box occupies its radius around
    it). A pulse releases at rate/pulse_duty while it lasts, but holds no more
    than one pulse's parcels, whose volume against the grown box's bounds the
    fill too (the only bound of an instantaneous pulse). Infinite for a
    standing inlet.
    """
    f = config.feed
    speed = float(np.linalg.norm(vel))
    radius = (3 * mean_volume_m3 / (4 * math.pi)) ** (1 / 3)
    duty = f.pulse_duty if f.pulsed else 1.0
    stream = (f.parcels_per_second * mean_volume_m3 / (duty * box.cross_section_m2(vel / speed, margin_m=radius)
                                                        * speed)
              if speed > 0 and duty > 0 else math.inf)
    if not f.pulsed:
        return stream
    per_pulse = f.parcels_per_second * 2 * math.pi / (config.geometry.blades_per_disc * config.operation.omega_radps)
    return min(stream, per_pulse * mean_volume_m3 / float(np.prod(box.lengths + 2 * radius)))


def _resampled_inlet(config: Config, landings: LandingSet, *, side: int, t: np.ndarray, streams: dict) -> tuple:
    """One disc's releases resampled from a measured landing set: (t, disc, size class, pos, vel, alt_pos).

    Each parcel is one of the set's states (``landings``, this disc's or the
    other disc's, in disc axes), drawn with replacement with probability
    proportional to its mass, put in this disc's axes: its size, position and
    velocity together, so their correlations (small spheres fall slower
    through the air) hold. A draw that would overlap an earlier parcel is
    drawn again. ``alt_pos_m`` holds other drawn positions of the set.
    """
    f = config.feed
    world_pos, world_vel, state_class = _world_states(config, landings, side=side)
    draw = _resampler(landings)
    chosen = np.zeros(len(t), int)

    def candidate(i):
        j = int(draw(streams["points"].random()))
        chosen[i] = j
        return world_pos[j], world_vel[j], landings.diameter_m[j] / 2

    failure = (f"feed.landings_file = {f.landings_file!r}: cannot release {f.parcels_per_second:g} parcels/s from "
               f"its states without overlap; lower feed.parcels_per_second")
    pos, vel, _ = _place_without_overlap(t, candidate, horizon_s=_clearing_time_s(landings), failure=failure)
    alt = world_pos[draw(streams["alternatives"].random((len(t), RELEASE_ALTERNATIVES)))]
    return t, np.full(len(t), side), state_class[chosen], pos, vel, alt


def _replayed_inlet(config: Config, landings: LandingSet, *, side: int, duration_s: float, streams: dict) -> tuple:
    """One disc's releases replaying a landing set: every state at its measured time (< ``duration_s``).

    ``landings`` holds this disc's states (or the other disc's, mirrored);
    the run's t = 0 stands for the measured run's spreading start, so the
    feed's delay from the hopper, its rise and its fall are the measured
    ones. The states are released as measured (the stepper postpones one
    whose point is taken); ``alt_pos_m`` holds resampled positions of the set.
    """
    world_pos, world_vel, state_class = _world_states(config, landings, side=side)
    rows = np.flatnonzero((landings.time_s >= 0) & (landings.time_s < duration_s))
    draw = _resampler(landings)
    alt = world_pos[draw(streams["alternatives"].random((len(rows), RELEASE_ALTERNATIVES)))]
    return (landings.time_s[rows], np.full(len(rows), side), state_class[rows], world_pos[rows], world_vel[rows],
            alt)


def _clearing_time_s(landings: LandingSet) -> float:
    """How long a released parcel may still overlap a later release point of the set.

    Measured states lie on a shell around the bladed volume (where the full
    scene hands falling parcels to MuJoCo), spread over it, and parcels leave
    it toward the face: a parcel is clear of every release point once it has
    moved the largest two radii (and 2 mm) off it at the speed toward the face;
    the 1st percentile of that speed, at least 0.1 m/s (a state moving along
    the shell would otherwise keep every later one waiting).
    """
    toward = np.percentile(np.abs(landings.vel_disc_mps[:, 0]), 1.0)
    return (float(landings.diameter_m.max()) + 0.002) / max(float(toward), 0.1)


def _world_states(config: Config, landings: LandingSet, *, side: int) -> tuple:
    """A landing set's states put on disc ``side``: (pos (N, 3), vel (N, 3)) in world, size class (N,)."""
    g = config.geometry
    axes = frames.disc_axes(side=side, tilt_rad=math.radians(g.disc_tilt_deg))
    centre = frames.disc_centre(side=side, spacing_m=g.disc_spacing_m)
    diameters = np.asarray(config.material.size_classes_mm, float) / 1000
    classes = np.argmin(np.abs(landings.diameter_m[:, None] - diameters[None, :]), axis=1)
    # rows of axes are x', y', z' in world: local @ axes is the world vector
    return centre + landings.pos_disc_m @ axes, landings.vel_disc_mps @ axes, classes


def _resampler(landings: LandingSet):
    """``draw(u)``: indices of the set's states for uniforms ``u`` in [0, 1), mass-weighted (inverse CDF)."""
    cdf = np.cumsum(landings.mass_kg) / landings.mass_kg.sum()
    return lambda u: np.minimum(np.searchsorted(cdf, u, side="right"), landings.size - 1)
