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

from spreader_mj.sim.events import AIRBORNE, LANDED, ON_UNIT, PENDING, REMOVAL_REASONS, REMOVED, Events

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

DEFINITIONS: dict[str, str] = {
    "weighted_percentile": (
        "The p-th mass-weighted percentile of values x_i with masses m_i is the smallest x_k such that "
        "the mass of parcels with x_i <= x_k is at least p/100 of the total mass (the inverse of the "
        "cumulative mass distribution, no interpolation)."),
    "throw_distance_p50_m": (
        "Mass-weighted 50th percentile of the landing y (metres along the throw side from the "
        "central point between the discs) over the parcels that have landed."),
    "throw_distance_p90_m": "Mass-weighted 90th percentile of landing y over the landed parcels.",
    "throw_distance_p95_m": (
        "Mass-weighted 95th percentile of landing y over the landed parcels: the effective throwing distance."),
    "exit_speed_mean_mps": (
        "Unweighted mean over parcels of the world-frame speed |v| at which each parcel left the throwing unit."),
    "exit_speed_p5_mps": (
        "Unweighted 5th percentile over parcels of the exit speed (numpy linear interpolation)."),
    "exit_speed_p95_mps": (
        "Unweighted 95th percentile over parcels of the exit speed (numpy linear interpolation)."),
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
    "overall_scattering_angle_deg": (
        "Angle spanned by the two-disc stream from one outer edge to the other: outer_px + outer_nx "
        "(2 x outer edge when the second disc is the mirror image of the first)."),
    "overlap_separation_deg": (
        "Angle between the two discs' inner edges: inner_px + inner_nx (2 x inner edge for a mirrored "
        "stream); negative means the streams overlap by that angle, positive that they separate."),
    "mass_fed_kg": "Mass fed to the throwing unit: the given fed mass, else the sum of all parcel masses.",
    "mass_pending_kg": "Mass of parcels fed but not yet released (state pending).",
    "mass_on_unit_kg": "Mass of parcels on or about the throwing unit (state on_unit).",
    "mass_airborne_kg": "Mass of parcels in flight (state airborne).",
    "mass_landed_kg": "Mass of parcels on the ground (state landed).",
    "mass_removed_kg": (
        "Mass of parcels a guard removed because the failure was theirs alone (state removed: squeezed "
        "into another particle, sunk into steel or the ground, faster than the machine can make them, or "
        "through a blade); see 'removals'."),
    "mass_lost_kg": (
        "Fed mass not accounted for: fed - (pending + on_unit + airborne + landed + removed); includes "
        "parcels flagged lost and any fed mass missing from the table."),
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


def throw_distance(land_y, mass) -> dict:
    """Mass-weighted 50th, 90th, 95th percentiles of landing y (``DEFINITIONS``).

    ``land_y`` (N,) landing y of each parcel (NaN for parcels that have not
    landed, which are left out), ``mass`` (N,) or scalar parcel mass. Returns
    ``{"p50", "p90", "p95"}`` in metres plus ``"parcels"`` (landed parcels used)
    and ``"mass_kg"`` (their mass). Raises ``ValueError`` when none has landed.
    """
    y = np.asarray(land_y, dtype=float).reshape(-1)
    m = np.broadcast_to(np.asarray(mass, dtype=float), y.shape)
    ok = np.isfinite(y) & np.isfinite(m)
    p50, p90, p95 = weighted_percentile(y[ok], m[ok], [50.0, 90.0, 95.0])
    return {"p50": float(p50), "p90": float(p90), "p95": float(p95),
            "parcels": int(ok.sum()), "mass_kg": float(m[ok].sum())}


def exit_speed_stats(exit_vel) -> dict:
    """Exit speed |v| per parcel: unweighted mean, 5th and 95th percentiles.

    ``exit_vel`` (N,3); rows with NaN (not exited) are left out. Percentiles
    use numpy's default linear interpolation; every parcel counts once,
    whatever its mass. Returns ``{"mean", "p5", "p95", "parcels"}`` (m/s).
    Raises ``ValueError`` when no parcel has exited.
    """
    v = np.asarray(exit_vel, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(v), axis=1)
    if not np.any(ok):
        raise ValueError("no parcel has left the unit")
    s = np.linalg.norm(v[ok], axis=1)
    p5, p95 = np.percentile(s, [5.0, 95.0])
    return {"mean": float(s.mean()), "p5": float(p5), "p95": float(p95), "parcels": int(ok.sum())}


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
    n_bins = int(round(180.0 / _GRID_STEP_DEG))
    hist, _ = np.histogram(th[ok], bins=n_bins, range=(-90.0, 90.0), weights=w[ok])
    centres = -90.0 + _GRID_STEP_DEG * (np.arange(n_bins) + 0.5)
    half = int(math.ceil(4.0 * bandwidth_deg / _GRID_STEP_DEG))
    k = np.arange(-half, half + 1) * _GRID_STEP_DEG
    dens = np.convolve(hist, np.exp(-0.5 * (k / bandwidth_deg) ** 2), mode="same")
    i_max = int(np.argmax(dens))
    level = edge_fraction * dens[i_max]

    def crossing(step: int) -> float:
        i = i_max
        while 0 <= i + step < n_bins and dens[i + step] > level:
            i += step
        j = i + step
        if not 0 <= j < n_bins:
            return float(np.clip(centres[i] + 0.5 * step * _GRID_STEP_DEG, -90.0, 90.0))
        # dens[i] > level >= dens[j]: interpolate between the two grid points.
        return float(centres[i] + step * _GRID_STEP_DEG * (dens[i] - level) / (dens[i] - dens[j]))

    return {"inner_edge_deg": crossing(-1), "outer_edge_deg": crossing(+1), "axis_deg": float(centres[i_max])}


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
    lo, hi = (float(v) for v in band_m)
    if not 0.0 <= lo < hi:
        raise ValueError(f"band_m must satisfy 0 <= lo < hi, got {band_m}")
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    a = np.asarray(apex, dtype=float).reshape(3)
    w = np.ones(len(p)) if weights is None else np.broadcast_to(np.asarray(weights, dtype=float), (len(p),))
    dx, dz = s * (p[:, 0] - a[0]), p[:, 2] - a[2]
    with np.errstate(invalid="ignore"):
        r = np.hypot(dx, dz)
        ok = np.all(np.isfinite(p), axis=1) & np.isfinite(w) & (dz > 0)
    n = int(np.count_nonzero(ok & (r >= lo) & (r <= hi)))
    if n < max(1, min_particles):
        raise ValueError(f"only {n} particles above the apex between {lo:g} and {hi:g} m from it "
                         f"(need {min_particles})")
    wb = w[ok] * band_weights(r[ok], (lo, hi))
    keep = wb > 0
    edges = density_edges(np.degrees(np.arctan2(dx[ok][keep], dz[ok][keep])), wb[keep],
                          bandwidth_deg=bandwidth_deg, edge_fraction=edge_fraction)
    return {"inner_edge_deg": edges["inner_edge_deg"], "outer_edge_deg": edges["outer_edge_deg"],
            "scattering_angle_deg": edges["outer_edge_deg"] - edges["inner_edge_deg"],
            "axis_deg": edges["axis_deg"], "particles": n, "band_m": [lo, hi],
            "bandwidth_deg": float(bandwidth_deg), "edge_fraction": float(edge_fraction)}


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
    """Two-disc angles from each disc's :func:`fan_angles` (``DEFINITIONS``).

    overall_scattering_angle_deg = outer_px + outer_nx;
    overlap_separation_deg = inner_px + inner_nx (negative: overlap, positive: separation).
    """
    return {"overall_scattering_angle_deg": float(px["outer_edge_deg"] + nx["outer_edge_deg"]),
            "overlap_separation_deg": float(px["inner_edge_deg"] + nx["inner_edge_deg"]),
            "particles": int(px.get("particles", 0) + nx.get("particles", 0))}


def mirrored_fan_angles(single: dict) -> dict:
    """Two-disc angles of a stream mirrored in x = 0, as the study reconstructs them.

    overall_scattering_angle_deg = 2·outer; overlap_separation_deg = 2·inner.
    ``particles`` is the single disc's count (the mirror adds no information).
    """
    return {"overall_scattering_angle_deg": float(2.0 * single["outer_edge_deg"]),
            "overlap_separation_deg": float(2.0 * single["inner_edge_deg"]),
            "particles": int(single.get("particles", 0))}


def mass_balance(events: Events, *, fed_mass: float | None = None) -> dict:
    """Where the fed mass is, in kg, from the state codes (``DEFINITIONS``).

    Returns ``{"fed", "pending", "on_unit", "airborne", "landed", "removed", "lost"}``:
    per-state sums of ``mass_kg``; ``fed`` is ``fed_mass`` if given, else the
    sum over all rows; ``lost`` = fed − (pending + on_unit + airborne + landed
    + removed), which covers parcels in state LOST and fed mass the table lacks.
    """
    m = np.asarray(events.mass_kg, dtype=float)
    st = np.asarray(events.state)
    mm = np.where(np.isfinite(m), m, 0.0)

    def total(code: int) -> float:
        return float(mm[st == code].sum())

    out = {"fed": float(mm.sum()) if fed_mass is None else float(fed_mass),
           "pending": total(PENDING), "on_unit": total(ON_UNIT),
           "airborne": total(AIRBORNE), "landed": total(LANDED), "removed": total(REMOVED)}
    out["lost"] = out["fed"] - (out["pending"] + out["on_unit"] + out["airborne"] + out["landed"] + out["removed"])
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
