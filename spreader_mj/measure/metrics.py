"""Measurements of a run (SPEC §4.3), as plain functions on arrays and event tables.

Every reported quantity is defined here once, in its function's docstring and
in :data:`DEFINITIONS` (copied verbatim into summary.json), and each result
says how many parcels it rests on.

The study's view (SPEC §4.3): a camera on the throw side looks along -y, so the
image shows the stream's x–z cross-section with image vertical = world z and
image right = world -x. Fan angles are measured in that x–z plane.
"""

from __future__ import annotations

import math

import numpy as np

from spreader_mj.config.params import Config
from spreader_mj.sim.events import AIRBORNE, LANDED, ON_UNIT, PENDING, REMOVAL_REASONS, REMOVED, Events
from spreader_mj.config.derived import spreading_start_s

FAN_BAND_M = (0.5, 2.0)
"""Near-outlet band of the fan: x-z distance from the apex (m) of the particles whose angles count.

The outlet has a size (the middle 90 % of exit points spans about 0.1 m), which
widens angles about its median point by up to ~7 deg at 0.5 m and ~2 deg at 2 m;
up to 2 m (~0.1 s of flight) gravity has barely bent the young stream, while
farther out slowed and falling parcels spread across every angle."""
FAN_BAND_RAMP_M = 0.1
"""Width of the ramps that soften the band's two limits: a particle's weight goes from 0 to 1 over
±0.05 m about each limit (1/2 on it), so the angles change continuously as particles move."""
FAN_BANDWIDTH_DEG = 3.0
"""Width (Gaussian sigma, deg) of the kernel that smooths the angular density of the fan."""
FAN_EDGE_FRACTION = 0.5
"""An edge is where the smoothed angular density has fallen to this fraction of its peak."""
MIN_FAN_PARTICLES = 20
"""Fewest particles in the band a fan-angle estimate may rest on (else ValueError; callers report null)."""
RELIABLE_FAN_PARTICLES = 150
"""Particles in the band needed for a reliable fan (measured on real runs, resampled: from 150 on the
image-based and particle-based edges agreed within 1.3 deg in every case; with 100-150 a few edges
differed by more than 1.5 deg, below 100 the density's peak jumped between lobes by up to 19 deg)."""
FAN_SE_RESAMPLES = 200
"""Bootstrap resamples behind the standard errors of the fan edges (:func:`fan_edge_spread`)."""
SE_RESAMPLES = 200
"""Block-bootstrap resamples behind the standard errors of the stream metrics (:func:`block_multiplicities`)."""
SE_BLOCK_S = 0.05
"""Feed-time block of the block bootstrap (s): parcels fed within one block are drawn together, so
that what they share (the blade that took them, each other's company on it: the residence on the
unit is 0.02-0.06 s at 700 rpm, a blade passes every 0.02 s) is not counted as independent."""
SE_MIN_BLOCKS = 2
"""Fewest feed-time blocks a window must span for a block-bootstrap SE. With one block every
resample is the sample and the SE would read 0, a false certainty: the metric is then reported
without an SE (null). With few blocks the SE is itself rough (an estimate from a handful of
block draws); the default 2 s run's window spans 31."""

DEFINITIONS: dict[str, str] = {
    "weighted_percentile": (
        "The p-th mass-weighted percentile of values x_i with masses m_i is the smallest x_k such that "
        "the mass of parcels with x_i <= x_k is at least p/100 of the total mass (the inverse of the "
        "cumulative mass distribution, no interpolation)."),
    "steady_window": (
        "The parcels every stream metric counts: those fed in [start, end] (s on the run's clock), "
        "start = spreading start + measure.steady_start_s (the start-up transient left out), end = run "
        "duration - measure.steady_end_margin_s (parcels fed later may not have been thrown or crossed the "
        "fan's band by the run's end). Every parcel that left the unit has been flown to the ground."),
    "block_bootstrap_se": (
        "Standard error of a stream metric (*_se keys): the standard deviation of the metric over 200 "
        "resamples (seed 0) that draw, with replacement, the window's 0.05 s blocks of feed time, each "
        "block with all its parcels (and, for fans, every instant each parcel was seen at), so that "
        "correlated parcels and instants are not counted as independent. Null where the window's parcels "
        "span a single block: one block gives no standard error."),
    "throw_distance_p50_m": (
        "Mass-weighted 50th percentile of the landing y (metres along the throw side from the "
        "central point between the discs) over the thrown parcels fed in the steady window, all of them "
        "flown to the ground (those still in the air at the run's end by the flight model)."),
    "throw_distance_p90_m": "Mass-weighted 90th percentile of landing y over the thrown parcels of the window.",
    "throw_distance_p95_m": (
        "Mass-weighted 95th percentile of landing y over the thrown parcels of the window: the effective "
        "throwing distance."),
    "exit_speed_mean_mps": (
        "Unweighted mean over the thrown parcels fed in the steady window of the world-frame speed |v| at "
        "which each left the throwing unit."),
    "exit_speed_p5_mps": (
        "Unweighted 5th percentile over parcels of the exit speed (numpy linear interpolation)."),
    "exit_speed_p95_mps": (
        "Unweighted 95th percentile over parcels of the exit speed (numpy linear interpolation)."),
    "exit_elevation_deg": (
        "Angle of each thrown parcel's exit velocity above the horizontal, asin(v_z / |v|), in degrees, over "
        "the thrown parcels fed in the steady window: unweighted mean, 5th and 95th percentiles."),
    "outlet_point_m": (
        "Apex of one disc's stream: the component-wise median of the exit positions of that disc's "
        "parcels that have left the unit."),
    "fan_angle": (
        "Angle of an airborne particle about its disc's apex in the x-z plane (the camera view along -y), "
        "from the vertical: atan2(side*(x - x_apex), z - z_apex), positive when leaning away from the "
        "central plane x = 0 (side = +1 for disc_px, -1 for disc_nx)."),
    "fan_band": (
        "The part of the stream the fan is measured on, near the outlet: the disc's parcels airborne at the "
        "snapshot, above the apex (z > z_apex), whose x-z distance from the apex sqrt((x - x_apex)^2 + "
        "(z - z_apex)^2) lies in band_m (default 0.5 m to 2.0 m); 'particles' counts them. Each limit is "
        "softened by a linear ramp 0.1 m wide centred on it (weight 1/2 on the limit) so that the angles "
        "change continuously as particles move. Every parcel weighs the same otherwise (parcels carry equal "
        "mass, so this is also the mass-weighted fan)."),
    "fan_density": (
        "Angular density of the fan: the fan angles of the particles in the band, each smoothed by a Gaussian "
        "of bandwidth_deg (default 3 deg), summed. Its maximum is the fan's axis (axis_deg)."),
    "inner_edge_deg": (
        "Edge of one disc's stream nearer the central plane, at the snapshot: going from the axis toward "
        "the central plane, the first angle at which the fan density has fallen to edge_fraction (default "
        "0.5, i.e. half) of its peak (linear interpolation on a 0.05 deg grid); positive when it leans "
        "away from the central plane. For a fan of uniform density it is the fan's true edge whatever the "
        "bandwidth; isolated or slowed parcels outside the dense stream do not move it."),
    "outer_edge_deg": (
        "Edge of one disc's stream farther from the central plane: going from the axis away from the "
        "central plane, the first angle at which the fan density has fallen to edge_fraction of its peak."),
    "axis_deg": "Angle of the fan density's maximum: the direction in which the stream is densest.",
    "edge_se_deg": (
        "Statistical spread of an edge angle (inner_edge_se_deg, outer_edge_se_deg): the standard deviation "
        "of the edge over 200 bootstrap resamples (with replacement, seed 0) of the disc's airborne parcels "
        "at the snapshot, about the same apex. It is the sampling error of an edge resting on 'particles' "
        "parcels; two runs of the same stream differ by more than 3 x sqrt(se_1^2 + se_2^2) with a "
        "probability of about 0.3 %."),
    "scattering_angle_deg": "Single-disc scattering angle: outer edge angle minus inner edge angle.",
    "long_exposure": (
        "fan_particles is measured as a long exposure: the disc's parcels fed in the steady window, seen "
        "at every instant of measure.exposure_rate_hz from the window's start to the run's end, all their "
        "sightings in the band summed into one angular density (each sighting weighted as in fan_band), "
        "about the apex of the window's parcels; 'particles' counts the distinct parcels seen in the band, "
        "'sightings' their sightings. fan_snapshot is the study's one instant (camera.snapshot_after_s "
        "after spreading starts) from all the disc's airborne parcels, measured the same way."),
    "combined_fan": (
        "The two-disc stream's fan measured directly: the sightings of every parcel of both streams (for "
        "one disc mirrored, the stream and its mirror image in x = 0) about a common apex, the midpoint "
        "of the two discs' apexes (on x = 0), in the band 0.5-2 m from it; angles from the vertical "
        "toward the disc_px side. The sightings are split at their median angle; each edge is the "
        "outermost angle at which the angular density of its side's sightings reaches half that density's "
        "peak. overall_scattering_angle_deg is the angle between the edges (>= 0 whether or not the "
        "streams cross); px_outer_edge_deg / nx_outer_edge_deg each lean away from the central plane "
        "toward that disc's side when positive."),
    "overall_scattering_angle_deg": (
        "Angle spanned by the two-disc stream from one outermost edge to the other, measured directly on "
        "the combined fan (combined_fan)."),
    "outer_px_plus_outer_nx_deg": (
        "The study's formula for the overall scattering angle: outer_px + outer_nx (2 x outer edge for a "
        "mirrored stream, study_2x_outer_edge_deg). Where the outer edges lean past the vertical toward "
        "the other disc the streams cross and this comes out small or negative: it is then not the angle "
        "the stream spans (that is overall_scattering_angle_deg)."),
    "overlap_separation_deg": (
        "Angle between the two discs' inner edges: inner_px + inner_nx (the study's 2 x inner edge for a "
        "mirrored stream, study_2x_inner_edge_deg); negative means the streams overlap by that angle, "
        "positive that they separate."),
    "mass_fed_kg": "Mass fed to the throwing unit: the given fed mass, else the sum of all parcel masses.",
    "mass_pending_kg": "Mass of parcels fed but not yet released (state pending).",
    "mass_on_unit_kg": "Mass of parcels on or about the throwing unit (state on_unit).",
    "mass_landed_by_end_kg": "Mass of parcels on the ground when the simulated time ended.",
    "mass_airborne_at_end_flown_on_kg": (
        "Mass of parcels in the air when the simulated time ended, flown on to the ground afterwards by "
        "the flight model (they have a landing point)."),
    "mass_airborne_kg": "Mass of parcels left in flight that never reached the ground (state airborne).",
    "mass_removed_kg": (
        "Mass of parcels a guard removed because the failure was theirs alone (state removed: squeezed "
        "into another particle, sunk into steel or the ground, faster than the machine can make them, or "
        "through a blade); see 'removals'."),
    "mass_lost_kg": (
        "Fed mass not accounted for: fed - (pending + on_unit + landed_by_end + airborne_at_end_flown_on + "
        "airborne + removed); includes parcels flagged lost and any fed mass missing from the table."),
    "removals": (
        "Parcels removed by a guard (state removed): count, mass_kg, fraction_of_fed_mass (of the mass "
        "released by the end of the run) and by_reason, the count per reason (squeeze, penetration, "
        "energy, tunnelling). The run stops once the removed mass exceeds "
        "solver.max_removed_mass_fraction of the run's feed. Each removal's reason, time, place and "
        "speed are in events.npz (removal_*)."),
}


def weighted_percentile(values, weights, p):
    """Mass-weighted percentile(s) ``p`` (0–100) of ``values`` (see ``DEFINITIONS``).

    Sort the values; with cumulative mass fraction F_k = Σ_{i<=k} m_i / Σ m_i,
    return the first x_k with F_k >= p/100 (to a relative 1e-12, so that equal
    weights hit their exact steps). p = 0 gives the minimum, p = 100 the maximum.
    Zero weights are ignored.
    ``p`` may be a scalar or a sequence. NaN values (and their weights) are
    dropped; raises ``ValueError`` when nothing with positive weight is left.
    """
    x = np.asarray(values, dtype=float).reshape(-1)
    w = np.broadcast_to(np.asarray(weights, dtype=float), x.shape).reshape(-1)
    ok = np.isfinite(x) & np.isfinite(w)
    if np.any(w[ok] < 0):
        raise ValueError("weights must be non-negative")
    ok &= w > 0  # zero-weight values do not move the distribution
    x, w = x[ok], w[ok]
    total = w.sum()
    if not x.size or not total > 0:
        raise ValueError("no values with positive weight")
    order = np.argsort(x, kind="stable")
    x, w = x[order], w[order]
    frac = np.cumsum(w) / total
    q = np.asarray(p, dtype=float) / 100.0
    if np.any((q < 0) | (q > 1)):
        raise ValueError("percentiles must lie in [0, 100]")
    k = np.searchsorted(frac, q * (1.0 - 1e-12), side="left")
    out = x[np.clip(k, 0, x.size - 1)]
    return float(out) if np.ndim(out) == 0 else out


def steady_window_s(config: Config) -> tuple[float, float]:
    """The steady window (``DEFINITIONS["steady_window"]``): (start, end) of the feed times, s.

    start = spreading start + ``measure.steady_start_s``; end = ``run.duration_s`` −
    ``measure.steady_end_margin_s``. The window is empty when end <= start (a run too
    short to have a steady stream); callers then report null.
    """
    start = spreading_start_s(config) + config.measure.steady_start_s
    return float(start), float(config.run.duration_s - config.measure.steady_end_margin_s)


def in_window(feed_time_s, window_s) -> np.ndarray:
    """(N,) bool: fed within ``window_s`` = (start, end), ends included."""
    t = np.asarray(feed_time_s, dtype=float)
    with np.errstate(invalid="ignore"):
        return (t >= window_s[0]) & (t <= window_s[1])


def block_multiplicities(feed_time_s, *, block_s: float = SE_BLOCK_S, resamples: int = SE_RESAMPLES,
                         seed: int = 0):
    """Block-bootstrap resamples of N parcels (``DEFINITIONS["block_bootstrap_se"]``).

    The parcels' feed times ``feed_time_s`` (N,) are cut into blocks of
    ``block_s``; each resample draws as many blocks as there are, with
    replacement. Yields, per resample, the (N,) integer number of times each
    parcel was drawn, which a statistic takes as weights; nothing when the
    parcels span fewer than :data:`SE_MIN_BLOCKS` blocks (the SEs are then NaN).
    """
    t = np.asarray(feed_time_s, dtype=float).reshape(-1)
    if not block_s > 0:
        raise ValueError(f"block_s must be positive, got {block_s}")
    if not len(t):
        return
    _, block = np.unique(np.floor((t - t.min()) / block_s).astype(np.int64), return_inverse=True)
    n_blocks = int(block.max()) + 1
    if n_blocks < SE_MIN_BLOCKS:
        return
    rng = np.random.default_rng(seed)
    for _ in range(resamples):
        yield np.bincount(rng.integers(0, n_blocks, n_blocks), minlength=n_blocks)[block]


def _spread(values, *, columns: int) -> np.ndarray:
    """Standard deviation (ddof 1) of each of the ``columns`` columns of resampled statistics
    (a list of rows, possibly empty); NaN with fewer than 2 finite rows."""
    v = np.asarray(values, dtype=float).reshape(-1, columns)
    v = v[np.all(np.isfinite(v), axis=1)]
    return v.std(axis=0, ddof=1) if len(v) > 1 else np.full(columns, np.nan)


def throw_distance(land_y, mass, *, feed_time_s=None, resamples: int = SE_RESAMPLES) -> dict:
    """Mass-weighted 50th, 90th, 95th percentiles of landing y (``DEFINITIONS``), with SEs.

    ``land_y`` (N,) landing y of each parcel (NaN for parcels that have not
    landed, which are left out), ``mass`` (N,) or scalar parcel mass,
    ``feed_time_s`` (N,) their feed times for the block-bootstrap standard
    errors (None: no SEs). Returns ``{"p50", "p90", "p95"}`` in metres,
    ``"p50_se", "p90_se", "p95_se"`` (m, with ``feed_time_s``) plus
    ``"parcels"`` (landed parcels used) and ``"mass_kg"`` (their mass).
    Raises ``ValueError`` when none has landed.
    """
    y = np.asarray(land_y, dtype=float).reshape(-1)
    m = np.broadcast_to(np.asarray(mass, dtype=float), y.shape)
    ok = np.isfinite(y) & np.isfinite(m)
    qs = [50.0, 90.0, 95.0]
    p50, p90, p95 = weighted_percentile(y[ok], m[ok], qs)
    out = {"p50": float(p50), "p90": float(p90), "p95": float(p95),
           "parcels": int(ok.sum()), "mass_kg": float(m[ok].sum())}
    if feed_time_s is not None:
        t = np.asarray(feed_time_s, dtype=float).reshape(-1)[ok]
        se = _spread([weighted_percentile(y[ok], m[ok] * k, qs) for k in block_multiplicities(t, resamples=resamples)],
                     columns=3)
        out.update(p50_se=float(se[0]), p90_se=float(se[1]), p95_se=float(se[2]))
    return out


def _mean_p5_p95(values, feed_time_s, resamples: int) -> dict:
    """Unweighted mean, 5th and 95th percentiles of ``values`` (N,), with block-bootstrap SEs
    over ``feed_time_s`` (N,; None: none)."""

    def stats(x):
        p5, p95 = np.percentile(x, [5.0, 95.0])
        return float(x.mean()), float(p5), float(p95)

    mean, p5, p95 = stats(values)
    out = {"mean": mean, "p5": p5, "p95": p95, "parcels": len(values)}
    if feed_time_s is not None:
        t = np.asarray(feed_time_s, dtype=float).reshape(-1)
        se = _spread([stats(np.repeat(values, k)) for k in block_multiplicities(t, resamples=resamples)], columns=3)
        out.update(mean_se=float(se[0]), p5_se=float(se[1]), p95_se=float(se[2]))
    return out


def _exited(exit_vel, feed_time_s) -> tuple[np.ndarray, np.ndarray | None]:
    """(exit velocities (M, 3) of the parcels that left the unit, their feed times (M,) or None)."""
    v = np.asarray(exit_vel, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(v), axis=1)
    if not np.any(ok):
        raise ValueError("no parcel has left the unit")
    return v[ok], None if feed_time_s is None else np.asarray(feed_time_s, dtype=float).reshape(-1)[ok]


def exit_speed_stats(exit_vel, *, feed_time_s=None, resamples: int = SE_RESAMPLES) -> dict:
    """Exit speed |v| per parcel: unweighted mean, 5th and 95th percentiles, with SEs.

    ``exit_vel`` (N,3); rows with NaN (not exited) are left out. Percentiles
    use numpy's default linear interpolation; every parcel counts once,
    whatever its mass. ``feed_time_s`` (N,): feed times for the
    block-bootstrap standard errors (None: none). Returns ``{"mean", "p5",
    "p95", "parcels"}`` (m/s) and, with ``feed_time_s``, ``"mean_se",
    "p5_se", "p95_se"``. Raises ``ValueError`` when no parcel has exited.
    """
    v, t = _exited(exit_vel, feed_time_s)
    return _mean_p5_p95(np.linalg.norm(v, axis=1), t, resamples)


def exit_elevation_stats(exit_vel, *, feed_time_s=None, resamples: int = SE_RESAMPLES) -> dict:
    """Exit elevation per parcel, degrees above the horizontal (asin(v_z / |v|)), as
    :func:`exit_speed_stats` gives the speed: ``{"mean", "p5", "p95", "parcels"}`` and SEs."""
    v, t = _exited(exit_vel, feed_time_s)
    return _mean_p5_p95(np.degrees(np.arcsin(v[:, 2] / np.linalg.norm(v, axis=1))), t, resamples)


def _side(disc) -> int:
    if isinstance(disc, str):
        disc = {"px": 1, "disc_px": 1, "nx": -1, "disc_nx": -1}.get(disc, disc)
    if disc not in (1, -1):
        raise ValueError(f"disc must be +1 (disc_px) or -1 (disc_nx), got {disc!r}")
    return int(disc)


def outlet_point(exit_pos, disc, side=None) -> np.ndarray:
    """Apex of one disc's stream: component-wise median of its parcels' exit positions.

    ``exit_pos`` (N,3); ``disc`` is either the per-parcel disc codes (N,), in
    which case ``side`` (+1/-1) picks the stream (``side`` may be omitted only
    if all rows belong to one disc), or a scalar ±1 saying the rows are all of
    that disc. NaN rows (not exited) are skipped. The median is used, not a
    mean, so that a few parcels leaving elsewhere (off a blade edge, a bounce)
    do not move the apex. Raises ``ValueError`` when no parcel has exited.
    """
    p = np.asarray(exit_pos, dtype=float).reshape(-1, 3)
    d = np.asarray(disc)
    if d.ndim == 0:
        _side(int(d))
        rows = np.ones(len(p), dtype=bool)
    else:
        if d.shape != (len(p),):
            raise ValueError("disc must be a scalar or one code per row")
        if side is None:
            codes = np.unique(d[np.all(np.isfinite(p), axis=1)])
            if codes.size > 1:
                raise ValueError("rows of both discs: say which side")
            rows = np.ones(len(p), dtype=bool)
        else:
            rows = d == _side(side)
    rows &= np.all(np.isfinite(p), axis=1)
    if not np.any(rows):
        raise ValueError("no exited parcel of that disc")
    return np.median(p[rows], axis=0)


_GRID_STEP_DEG = 0.05


def band_weights(distance_m, band_m=FAN_BAND_M, ramp_m: float = FAN_BAND_RAMP_M) -> np.ndarray:
    """Weight in the fan band of points at x–z distance ``distance_m`` from the apex (``DEFINITIONS``).

    1 inside, 0 outside, linear over ``ramp_m`` centred on each limit (1/2 on it).
    """
    r = np.asarray(distance_m, dtype=float)
    lo, hi = band_m
    if ramp_m <= 0:
        return ((r >= lo) & (r <= hi)).astype(float)
    return np.clip((r - lo) / ramp_m + 0.5, 0.0, 1.0) * np.clip((hi - r) / ramp_m + 0.5, 0.0, 1.0)



def density_edges(theta_deg, weights=None, *, bandwidth_deg: float = FAN_BANDWIDTH_DEG,
                  edge_fraction: float = FAN_EDGE_FRACTION) -> dict:
    """Axis and edges of a fan from its particles' (or pixels') angles (``DEFINITIONS``).

    ``theta_deg`` (N,) angles in (-90, 90), positive leaning away from the
    central plane; ``weights`` (N,) or None (each counts once). The angular
    density is the weighted histogram on a 0.05 deg grid convolved with a
    Gaussian of sigma ``bandwidth_deg``; the axis is its maximum; each edge is
    the first angle, going outward from the axis, at which the density falls
    to ``edge_fraction`` of the peak (linear interpolation between grid
    points; the grid's end, ±90 deg, if it never does). For a fan of uniform
    density with sharp edges and ``edge_fraction`` 0.5 the edges are the true
    ones whatever the bandwidth. Returns ``{"inner_edge_deg", "outer_edge_deg",
    "axis_deg"}``; raises ``ValueError`` with no positive weight.
    """
    th = np.asarray(theta_deg, dtype=float).reshape(-1)
    w = np.ones(th.shape) if weights is None else np.broadcast_to(np.asarray(weights, float), th.shape)
    ok = np.isfinite(th) & np.isfinite(w) & (w > 0) & (np.abs(th) <= 90.0)
    if not np.any(ok):
        raise ValueError("no angles with positive weight")
    if not (bandwidth_deg > 0 and 0.0 < edge_fraction < 1.0):
        raise ValueError("need bandwidth_deg > 0 and 0 < edge_fraction < 1")
    hist = np.bincount(_grid_bins(th[ok]), weights=w[ok], minlength=_N_BINS)
    return _edges_about_peak(_smooth(hist, bandwidth_deg), edge_fraction)


_N_BINS = int(round(180.0 / _GRID_STEP_DEG))
_CENTRES = -90.0 + _GRID_STEP_DEG * (np.arange(_N_BINS) + 0.5)


def _grid_bins(theta_deg: np.ndarray) -> np.ndarray:
    """Index on the 0.05 deg grid over [-90, 90] deg of each angle (as np.histogram bins them)."""
    return np.clip(((theta_deg + 90.0) / _GRID_STEP_DEG).astype(np.int64), 0, _N_BINS - 1)


def _smooth(hist: np.ndarray, bandwidth_deg: float) -> np.ndarray:
    """The grid histogram convolved with a Gaussian of sigma ``bandwidth_deg``: the angular density."""
    half = int(math.ceil(4.0 * bandwidth_deg / _GRID_STEP_DEG))
    k = np.arange(-half, half + 1) * _GRID_STEP_DEG
    return np.convolve(hist, np.exp(-0.5 * (k / bandwidth_deg) ** 2), mode="same")


def _crossing(dens: np.ndarray, i: int, step: int, level: float) -> float:
    """Angle between grid point ``i`` (above ``level``) and ``i + step`` (not above), interpolated."""
    j = i + step
    if not 0 <= j < len(dens):
        return float(np.clip(_CENTRES[i] + 0.5 * step * _GRID_STEP_DEG, -90.0, 90.0))
    return float(_CENTRES[i] + step * _GRID_STEP_DEG * (dens[i] - level) / (dens[i] - dens[j]))


def _edges_about_peak(dens: np.ndarray, edge_fraction: float) -> dict:
    """Axis and the first crossings of ``edge_fraction`` of the peak going each way from it."""
    i_max = int(np.argmax(dens))
    level = edge_fraction * dens[i_max]

    def walk(step: int) -> float:
        i = i_max
        while 0 <= i + step < len(dens) and dens[i + step] > level:
            i += step
        return _crossing(dens, i, step, level)

    return {"inner_edge_deg": walk(-1), "outer_edge_deg": walk(+1), "axis_deg": float(_CENTRES[i_max])}


def _outermost_crossing(dens: np.ndarray, edge_fraction: float, step: int) -> float:
    """The outermost angle (lowest for ``step`` -1, highest for +1) at which ``dens`` reaches
    ``edge_fraction`` of its peak."""
    level = edge_fraction * dens.max()
    above = np.flatnonzero(dens > level)
    return _crossing(dens, int(above[0] if step < 0 else above[-1]), step, level)


def fan_angles(positions, *, disc, apex, band_m=FAN_BAND_M, bandwidth_deg: float = FAN_BANDWIDTH_DEG,
               edge_fraction: float = FAN_EDGE_FRACTION, weights=None,
               min_particles: int = MIN_FAN_PARTICLES) -> dict:
    """Inner and outer edge angles of ONE disc's stream near the outlet, seen from the throw side.

    ``positions`` (M,3): that disc's particles at the snapshot time (NaN rows,
    i.e. not airborne, are skipped); ``disc`` its side (+1 disc_px, -1
    disc_nx); ``apex`` (3,) the outlet point (:func:`outlet_point`). Each
    particle's angle is θ = atan2(side·(x − x_apex), z − z_apex) in degrees:
    from the vertical, positive when it leans away from the central plane.

    Only the near-outlet band counts (``DEFINITIONS["fan_band"]``): particles
    above the apex whose x–z distance from it lies in ``band_m``, the limits
    softened by :func:`band_weights` (``particles`` counts those inside the
    hard limits, which ``min_particles`` applies to). Nearer,
    the angle is dominated by the outlet's size; farther, by parcels that
    drag has slowed and gravity turns back, which the x–z view puts at
    every angle around the outlet.

    The edges are where the angular density of those particles (Gaussian
    kernel of ``bandwidth_deg``; mass-weighted with ``weights``, else every
    particle counts once) falls to ``edge_fraction`` of its peak, going
    outward from the peak (:func:`density_edges`): the edges of the dense
    stream, not of its sparse fringe, so that they are what an image of the
    stream shows and do not depend on how many parcels stand for it.
    Scattering = outer − inner. Returns ``{"inner_edge_deg",
    "outer_edge_deg", "scattering_angle_deg", "axis_deg", "particles",
    "band_m", "bandwidth_deg", "edge_fraction"}``. Raises ``ValueError`` with
    fewer than ``min_particles`` particles in the band.
    """
    s = _side(disc)
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    w = np.ones(len(p)) if weights is None else np.broadcast_to(np.asarray(weights, dtype=float), (len(p),))
    rows, theta, wb, inside = band_points(p, side=s, apex=apex, band_m=band_m)
    wb = wb * w[rows]
    n = int(np.count_nonzero(inside))
    lo, hi = (float(v) for v in band_m)
    if n < max(1, min_particles):
        raise ValueError(f"only {n} particles above the apex between {lo:g} and {hi:g} m from it "
                         f"(need {min_particles})")
    keep = wb > 0
    edges = density_edges(theta[keep], wb[keep], bandwidth_deg=bandwidth_deg, edge_fraction=edge_fraction)
    return {"inner_edge_deg": edges["inner_edge_deg"], "outer_edge_deg": edges["outer_edge_deg"],
            "scattering_angle_deg": edges["outer_edge_deg"] - edges["inner_edge_deg"],
            "axis_deg": edges["axis_deg"], "particles": n, "band_m": [lo, hi],
            "bandwidth_deg": float(bandwidth_deg), "edge_fraction": float(edge_fraction)}


def band_points(positions, *, side, apex, band_m=FAN_BAND_M):
    """The points of ``positions`` (M, 3) in the fan band about ``apex`` (``DEFINITIONS["fan_band"]``).

    ``side`` +1/-1 turns angles so that positive leans away from the central
    plane; ``side`` 0 measures them toward +x (the combined fan of both discs).
    Returns (rows (K,) int: which points, theta_deg (K,), band weight (K,) in
    (0, 1], inside (K,) bool: within the hard limits). NaN rows are skipped.
    """
    s = 1 if side == 0 else _side(side)
    lo, hi = (float(v) for v in band_m)
    if not 0.0 <= lo < hi:
        raise ValueError(f"band_m must satisfy 0 <= lo < hi, got {band_m}")
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    a = np.asarray(apex, dtype=float).reshape(3)
    dx, dz = s * (p[:, 0] - a[0]), p[:, 2] - a[2]
    with np.errstate(invalid="ignore"):
        r = np.hypot(dx, dz)
        ok = np.all(np.isfinite(p), axis=1) & (dz > 0)
    wb = np.zeros(len(p))
    wb[ok] = band_weights(r[ok], (lo, hi))
    rows = np.flatnonzero(wb > 0)
    theta = np.degrees(np.arctan2(dx[rows], dz[rows]))
    return rows, theta, wb[rows], (r[rows] >= lo) & (r[rows] <= hi)


def exposure_samples(frames, rows) -> tuple[np.ndarray, np.ndarray]:
    """Every sighting, over the long exposure's instants, of the parcels ``rows`` selects.

    ``frames``: the run's exposure frames (each with ``parcel`` (n,) and
    ``pos_m`` (n, 3)); ``rows`` (N,) bool over the event table. Returns
    (parcel (K,) int, pos_m (K, 3)): one row per parcel per instant.
    """
    rows = np.asarray(rows, bool)
    ids = [np.asarray(f.parcel, np.int64) for f in frames]
    pos = [np.asarray(f.pos_m, float).reshape(-1, 3) for f in frames]
    if not ids:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    parcel, p = np.concatenate(ids), np.concatenate(pos)
    keep = rows[parcel]
    return parcel[keep], p[keep]


def _bootstrap_hists(bins, weights, parcel, feed_time_s, *, resamples: int, seed: int):
    """Per block-bootstrap resample (:func:`block_multiplicities` over the parcels seen), the grid
    histogram of sightings at grid ``bins`` (K,) with ``weights`` (K,) of ``parcel`` (K,)."""
    used, inverse = np.unique(parcel, return_inverse=True)
    for k in block_multiplicities(np.asarray(feed_time_s, float)[used], resamples=resamples, seed=seed):
        yield np.bincount(bins, weights=weights * k[inverse], minlength=_N_BINS)


def long_exposure_fan(parcel, pos_m, feed_time_s, *, side, apex, band_m=FAN_BAND_M,
                      bandwidth_deg: float = FAN_BANDWIDTH_DEG, edge_fraction: float = FAN_EDGE_FRACTION,
                      resamples: int = FAN_SE_RESAMPLES, seed: int = 0,
                      min_particles: int = MIN_FAN_PARTICLES) -> dict:
    """One disc's fan from the sightings of its parcels over many instants (a long exposure).

    ``parcel`` (K,), ``pos_m`` (K, 3): sightings (:func:`exposure_samples`) of
    disc ``side``'s parcels; ``feed_time_s`` (N,): the event table's feed
    times (indexed by ``parcel``); ``apex`` (3,). The angular density is that
    of :func:`fan_angles`, summed over every sighting in the band: a parcel
    counts once per instant it is seen in the band, as a photograph of a
    dense stream counts every particle in the frame. The edges' standard
    errors are block-bootstrap ones (``DEFINITIONS["block_bootstrap_se"]``):
    each resample redraws feed-time blocks of parcels with all their
    sightings, so the instants at which one parcel is seen again are not
    counted as independent. ``particles`` counts the distinct parcels seen
    inside the band's hard limits, ``sightings`` their sightings there; fewer
    than ``min_particles`` parcels raise ``ValueError``.
    """
    s = _side(side)
    parcel = np.asarray(parcel, np.int64).reshape(-1)
    rows, theta, wb, inside = band_points(pos_m, side=s, apex=apex, band_m=band_m)
    n = int(len(np.unique(parcel[rows][inside])))
    if n < max(1, min_particles):
        raise ValueError(f"only {n} parcels seen in the band {band_m[0]:g}-{band_m[1]:g} m from the apex "
                         f"(need {min_particles})")
    bins = _grid_bins(theta)
    hist = np.bincount(bins, weights=wb, minlength=_N_BINS)
    edges = _edges_about_peak(_smooth(hist, bandwidth_deg), edge_fraction)
    again = []
    for h in _bootstrap_hists(bins, wb, parcel[rows], feed_time_s, resamples=resamples, seed=seed):
        e = _edges_about_peak(_smooth(h, bandwidth_deg), edge_fraction) if h.any() else None
        again.append((e["inner_edge_deg"], e["outer_edge_deg"]) if e else (np.nan, np.nan))
    se = _spread(again, columns=2)
    scatter_se = _spread(np.diff(np.asarray(again, dtype=float).reshape(-1, 2), axis=1), columns=1)
    return {"inner_edge_deg": edges["inner_edge_deg"], "outer_edge_deg": edges["outer_edge_deg"],
            "scattering_angle_deg": edges["outer_edge_deg"] - edges["inner_edge_deg"],
            "axis_deg": edges["axis_deg"], "inner_edge_se_deg": float(se[0]), "outer_edge_se_deg": float(se[1]),
            "scattering_angle_se_deg": float(scatter_se[0]),
            "particles": n, "sightings": int(np.count_nonzero(inside)), "apex_m": [float(v) for v in apex],
            "band_m": [float(band_m[0]), float(band_m[1])], "bandwidth_deg": float(bandwidth_deg),
            "edge_fraction": float(edge_fraction)}


def common_apex(apexes: dict) -> np.ndarray:
    """The combined fan's apex (``DEFINITIONS["combined_fan"]``): midway between the two discs'
    apexes (3,) in ``apexes`` {side: apex}, on the central plane; for one disc, its apex moved onto
    the plane."""
    a = np.mean([np.asarray(v, float) for v in apexes.values()], axis=0)
    a[0] = 0.0
    return a


def combined_fan_edges(theta_deg, weights, *, bandwidth_deg: float = FAN_BANDWIDTH_DEG,
                       edge_fraction: float = FAN_EDGE_FRACTION, split_deg: float | None = None) -> tuple:
    """(overall, px outer, nx outer) deg of the combined fan (``DEFINITIONS["combined_fan"]``) of
    points at angles ``theta_deg`` (K,) toward +x about the common apex, weighted by ``weights`` (K,)
    (sightings, or an image's pixel brightness): the outermost half-peak crossings of the density of
    the points on each side of ``split_deg`` (default their weighted median angle). NaN for all
    three when one side holds no weight."""
    th = np.asarray(theta_deg, float).reshape(-1)
    w = np.asarray(weights, float).reshape(-1)
    split = weighted_percentile(th, w, 50.0) if split_deg is None else split_deg
    upper = th >= split
    bins = _grid_bins(th)
    h_lower = np.bincount(bins[~upper], weights=w[~upper], minlength=_N_BINS)
    h_upper = np.bincount(bins[upper], weights=w[upper], minlength=_N_BINS)
    if not (h_lower.any() and h_upper.any()):
        return (np.nan,) * 3
    lo = _outermost_crossing(_smooth(h_lower, bandwidth_deg), edge_fraction, -1)
    hi = _outermost_crossing(_smooth(h_upper, bandwidth_deg), edge_fraction, +1)
    return hi - lo, hi, -lo


def combined_fan(parcel, pos_m, feed_time_s, *, apex, band_m=FAN_BAND_M, bandwidth_deg: float = FAN_BANDWIDTH_DEG,
                 edge_fraction: float = FAN_EDGE_FRACTION, resamples: int = FAN_SE_RESAMPLES, seed: int = 0,
                 min_particles: int = MIN_FAN_PARTICLES) -> dict:
    """The combined fan of both discs' streams, measured directly (``DEFINITIONS["combined_fan"]``).

    ``parcel`` (K,), ``pos_m`` (K, 3): sightings of the parcels of both
    streams (a mirrored one-disc stream: its sightings and their mirror
    images in x = 0, under the same parcel ids); ``apex`` (3,): the common
    apex. Angles are taken about it toward +x (the disc_px side), over the
    band about it; the combined fan's edges are the outermost angles at which
    the angular density of the sightings on that side of their median angle
    reaches ``edge_fraction`` of its peak (so that each side's stream is
    measured against its own peak, as one disc's is), so crossing streams
    give the angle the two streams span together, never a negative one. Returns ``overall_scattering_angle_deg`` (px edge − nx edge, always
    ≥ 0), ``px_outer_edge_deg`` and ``nx_outer_edge_deg`` (each positive when
    it leans away from the central plane toward its own disc's side), their
    block-bootstrap SEs (``*_se_deg``), ``particles``, ``apex_m``.
    """
    parcel = np.asarray(parcel, np.int64).reshape(-1)
    rows, theta, wb, inside = band_points(pos_m, side=0, apex=apex, band_m=band_m)
    n = int(len(np.unique(parcel[rows][inside])))
    if n < max(1, min_particles):
        raise ValueError(f"only {n} parcels seen in the band about the common apex (need {min_particles})")
    split = weighted_percentile(theta, wb, 50.0)
    kw = dict(bandwidth_deg=bandwidth_deg, edge_fraction=edge_fraction, split_deg=split)
    overall, px, nx = combined_fan_edges(theta, wb, **kw)
    used, inverse = np.unique(parcel[rows], return_inverse=True)
    again = [combined_fan_edges(theta, wb * k[inverse], **kw)
             for k in block_multiplicities(np.asarray(feed_time_s, float)[used], resamples=resamples, seed=seed)]
    se = _spread(again, columns=3)
    return {"overall_scattering_angle_deg": overall, "overall_scattering_angle_se_deg": float(se[0]),
            "px_outer_edge_deg": px, "px_outer_edge_se_deg": float(se[1]),
            "nx_outer_edge_deg": nx, "nx_outer_edge_se_deg": float(se[2]),
            "particles": n, "apex_m": [float(v) for v in apex], "band_m": [float(band_m[0]), float(band_m[1])]}


def stream_fan_angles(events: Events, positions, *, side, mass_weighted: bool = False, **kwargs) -> dict:
    """:func:`fan_angles` of disc ``side``'s stream from an event table.

    ``positions`` (N,3) are snapshot positions aligned with the table's rows
    (NaN for parcels not airborne, as :func:`spreader_mj.sim.flight.fly_to_ground`
    gives them); the apex is :func:`outlet_point` of that disc. Every parcel
    counts once unless ``mass_weighted`` (the simulator's parcels carry equal
    mass, so both agree; an image, too, shows every parcel as one dot). The
    result also carries ``"apex_m"``.
    """
    s = _side(side)
    rows = events.disc == s
    apex = outlet_point(events.exit_pos_m, events.disc, side=s)
    pos = np.asarray(positions, dtype=float).reshape(-1, 3)
    if len(pos) != len(events):
        raise ValueError("positions must have one row per event")
    w = events.mass_kg[rows] if mass_weighted else None
    out = fan_angles(pos[rows], disc=s, apex=apex, weights=w, **kwargs)
    out["apex_m"] = [float(v) for v in apex]
    return out


def fan_edge_spread(events: Events, positions, *, side, resamples: int = FAN_SE_RESAMPLES, seed: int = 0) -> dict:
    """Bootstrap standard errors of :func:`stream_fan_angles`' edges (``DEFINITIONS["edge_se_deg"]``).

    The disc's airborne parcels (rows of ``positions`` (N, 3) that are finite)
    are drawn ``resamples`` times with replacement and the edges measured
    again about the same apex; resamples with too few particles in the band
    are skipped. Returns ``{"inner_edge_se_deg", "outer_edge_se_deg",
    "resamples"}`` (the resamples used). Raises ``ValueError`` when the fan
    itself cannot be measured.
    """
    s = _side(side)
    pos = np.asarray(positions, dtype=float).reshape(-1, 3)
    apex = np.asarray(stream_fan_angles(events, pos, side=s)["apex_m"])
    rows = np.flatnonzero((events.disc == s) & np.all(np.isfinite(pos), axis=1))
    rng = np.random.default_rng(seed)
    edges = []
    for _ in range(resamples):
        try:
            fan = fan_angles(pos[rng.choice(rows, len(rows))], disc=s, apex=apex)
        except ValueError:
            continue
        edges.append((fan["inner_edge_deg"], fan["outer_edge_deg"]))
    e = np.asarray(edges, float).reshape(-1, 2)
    spread = e.std(axis=0, ddof=1) if len(e) > 1 else np.full(2, np.nan)
    return {"inner_edge_se_deg": float(spread[0]), "outer_edge_se_deg": float(spread[1]), "resamples": len(e)}


def dual_fan_angles(px: dict, nx: dict) -> dict:
    """The study's two-disc formulas on each disc's edges (``DEFINITIONS``).

    outer_px_plus_outer_nx_deg = outer_px + outer_nx (what the study calls the
    overall scattering angle; not the angle the stream spans where the streams
    cross, which :func:`combined_fan` measures); overlap_separation_deg =
    inner_px + inner_nx (negative: overlap, positive: separation).
    """
    return {"outer_px_plus_outer_nx_deg": float(px["outer_edge_deg"] + nx["outer_edge_deg"]),
            "overlap_separation_deg": float(px["inner_edge_deg"] + nx["inner_edge_deg"]),
            "particles": int(px.get("particles", 0) + nx.get("particles", 0))}


def mirrored_fan_angles(single: dict) -> dict:
    """The study's two-disc formulas for a stream mirrored in x = 0: 2·outer and 2·inner.

    ``particles`` is the single disc's count (the mirror adds no information).
    """
    return {"study_2x_outer_edge_deg": float(2.0 * single["outer_edge_deg"]),
            "study_2x_inner_edge_deg": float(2.0 * single["inner_edge_deg"]),
            "particles": int(single.get("particles", 0))}


def mass_balance(events: Events, *, end_time_s: float, fed_mass: float | None = None) -> dict:
    """Where the fed mass is, in kg, from the state codes and landing times (``DEFINITIONS``).

    Returns ``{"fed", "pending", "on_unit", "landed_by_end",
    "airborne_at_end_flown_on", "airborne", "removed", "lost"}``: per-state sums of
    ``mass_kg``, the landed ones split at ``end_time_s`` (s) into those on the
    ground when the simulated time ended and those still in the air then and
    flown on to the ground; ``removed`` those a guard removed (state REMOVED);
    ``fed`` is ``fed_mass`` if given, else the sum over all rows; ``lost`` =
    fed − the rest, which covers parcels in state LOST and fed mass the table lacks.
    """
    m = np.asarray(events.mass_kg, dtype=float)
    st = np.asarray(events.state)
    mm = np.where(np.isfinite(m), m, 0.0)
    landed = st == LANDED
    by_end = landed & (events.land_time_s <= end_time_s)
    out = {"fed": float(mm.sum()) if fed_mass is None else float(fed_mass),
           "pending": float(mm[st == PENDING].sum()), "on_unit": float(mm[st == ON_UNIT].sum()),
           "landed_by_end": float(mm[by_end].sum()),
           "airborne_at_end_flown_on": float(mm[landed & ~by_end].sum()),
           "airborne": float(mm[st == AIRBORNE].sum()), "removed": float(mm[st == REMOVED].sum())}
    out["lost"] = out["fed"] - sum(v for k, v in out.items() if k != "fed")
    if math.isclose(out["lost"], 0.0, abs_tol=1e-12 * max(1.0, abs(out["fed"]))):
        out["lost"] = 0.0
    return out


def removals(events: Events) -> dict:
    """The parcels a guard removed (``DEFINITIONS["removals"]``), of the parcels in ``events``.

    Returns ``{"count", "mass_kg", "fraction_of_fed_mass", "by_reason": {reason: count}}``, every
    reason of :data:`~spreader_mj.sim.events.REMOVAL_REASONS` listed; the fraction is of the mass
    of the rows not pending (None when nothing was released).
    """
    removed = events.state == REMOVED
    mass = np.where(np.isfinite(events.mass_kg), events.mass_kg, 0.0)
    fed = float(mass[events.state != PENDING].sum())
    removed_kg = float(mass[removed].sum())
    codes = np.bincount(events.removal_reason[removed], minlength=len(REMOVAL_REASONS))
    return {"count": int(removed.sum()), "mass_kg": removed_kg,
            "fraction_of_fed_mass": removed_kg / fed if fed > 0 else None,
            "by_reason": {name: int(codes[k]) for k, name in enumerate(REMOVAL_REASONS) if name}}
