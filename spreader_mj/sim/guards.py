"""The guards that keep a run from producing garbage (see :mod:`spreader_mj.sim.stepping`).

=================  =========================================================
``non_finite``     NaN or inf anywhere in the state (:func:`check_stable`)
``tunnelling``     a particle centre crossed the mid-plane of a blade or disc
                   plate between two looks while inside its outline
                   (:class:`TunnellingGuard`)
``penetration``    a contact deeper than ``solver.max_penetration_ratio`` of
                   the particle radius, or two particles overlapping by more
                   than ``solver.max_squeeze_ratio`` of the smaller radius
                   (:class:`PenetrationGuard`)
``energy``         a particle faster than the machine can make it
                   (:func:`check_speeds`; the bound is the stepper's ``v_max``)
``pool``           more parcels alive than the pool holds (:func:`pool_guard`); a
                   default pool is first regrown and the run restarted
                   (:func:`~spreader_mj.sim.simulation.simulate`)
``feed``           a parcel's inlet patch blocked (by blades or particles) for
                   longer than ``FEED_BLOCK_PERIODS`` blade passings
                   (:func:`check_feed_wait`)
=================  =========================================================

A failure that is not local (``non_finite``, ``pool``, ``feed``) raises
:class:`GuardError` naming the guard, the time and what tripped it. The
failures of ``tunnelling``, ``penetration`` and ``energy`` are local to the
particles that tripped them: those guards return a :class:`LocalFailure`, and
the stepper removes just those parcels (state ``REMOVED``, with the reason,
time, place and speed in the events) and goes on, until the removed mass passes
``solver.max_removed_mass_fraction`` of the run's feed; then the guard's
diagnosis stops the run (:class:`~spreader_mj.sim.bookkeeping.Removals`).
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from spreader_mj.machine.model import side_name
from spreader_mj.sim.events import REMOVAL_REASONS
from spreader_mj.sim.vectors import in_axes

_UNSTABLE = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
             mujoco.mjtWarning.mjWARN_BADQACC)
_UNSTABLE_SLICE = slice(int(_UNSTABLE[0]), int(_UNSTABLE[-1]) + 1)  # consecutive in mjtWarning
_THIS_AND_NEXT = np.array([[0], [1]])  # s + _THIS_AND_NEXT: looks s and s + 1 (docs/performance_notes.md)

TUNNEL_CHECK_S = 1e-4
"""The tunnelling guard looks at least this often. Going round a plate's edge
from one face to the other takes a path of at least the plate's thickness plus
twice the sphere's diameter (> 6.5 mm for the 4 mm blades and 1.25 mm spheres),
more than 0.2 ms even at 30 m/s relative speed: a side change between two
looks 0.1 ms apart whose chord meets the plate inside its outline is
tunnelling, not an edge."""
FEED_BLOCK_PERIODS = 2.0
"""A parcel whose whole inlet patch stays blocked for this many blade-passing
periods (plus 10 ms) stops the run (guard ``feed``): a blade crossing the
patch alone blocks it for up to half a period."""


class GuardError(RuntimeError):
    """A guard stopped the run: ``guard`` names it, ``time_s`` says when."""

    def __init__(self, guard: str, time_s: float, detail: str):
        super().__init__(f"guard '{guard}' stopped the run at t = {time_s:.5f} s: {detail}")
        self.guard, self.time_s, self.detail = guard, time_s, detail


SQUEEZE, PENETRATION, ENERGY, TUNNELLING = (REMOVAL_REASONS.index(r) for r in
                                            ("squeeze", "penetration", "energy", "tunnelling"))
"""Removal reason codes (``events.removal_reason``) of the local failures."""


@dataclasses.dataclass(frozen=True)
class LocalFailure:
    """Particles that tripped a guard whose failure is theirs alone: the stepper removes them.

    Attributes:
      guard: the guard's name (``penetration``, ``energy``, ``tunnelling``).
      slots: (n,) pool slots of the offending particles, each once.
      reason: (n,) removal reason codes (:data:`~spreader_mj.sim.events.REMOVAL_REASONS`).
      time_s: when (s): the removal's time, or (n,) the crossings' for tunnelling.
      detail: the guard's diagnosis of the worst of them (what its stop would say).
      pos_m, speed_mps: (n, 3) m and (n,) m/s where and how fast they were, or None: the
        particles' state now (tunnelling gives the crossing's place and speed).
    """

    guard: str
    slots: np.ndarray
    reason: np.ndarray
    time_s: float | np.ndarray
    detail: str
    pos_m: np.ndarray | None = None
    speed_mps: np.ndarray | None = None


def check_stable(t: float, data: mujoco.MjData, warnings: np.ndarray, dt: float) -> None:
    """Guard ``non_finite``: MuJoCo checks qpos, qvel and qacc every step; when it meets a
    non-finite or huge value it resets the whole state and says so only in a warning
    counter (``warnings``, ``data.warning.number``): never let that pass. (So the state
    read after this is finite.)"""
    counts = warnings[_UNSTABLE_SLICE].tolist()
    if any(counts):
        warning = _UNSTABLE[[bool(n) for n in counts].index(True)]
        raise GuardError("non_finite", t, f"MuJoCo reset the simulation ({warning.name}, "
                         f"first at step {data.warning[warning].lastinfo}); the step "
                         f"{dt:g} s is too large for these contacts, or a state was not finite")


def check_speeds(t: float, speed2: np.ndarray, slots: np.ndarray, slot_parcel: np.ndarray,
                 v_max: float) -> LocalFailure | None:
    """Guard ``energy``: squared speeds ``speed2`` (n,) (m²/s²) of slots ``slots`` (n,) against
    ``v_max`` (m/s); ``slot_parcel`` (P,) names the parcel of each slot. Returns the particles
    beyond the bound, or None."""
    if len(slots):
        worst = int(speed2.argmax())
        if speed2[worst] > v_max ** 2:
            fast = (speed2 > v_max ** 2).nonzero()[0]
            return LocalFailure("energy", slots[fast], np.full(len(fast), ENERGY), t,
                                f"particle {slot_parcel[slots[worst]]} at {math.sqrt(speed2[worst]):.1f} m/s "
                                f"exceeds the {v_max:.1f} m/s the machine can give",
                                speed_mps=np.sqrt(speed2[fast]))
    return None


def check_feed_wait(t: float, parcel: int, wait_s: float, limit_s: float) -> None:
    """Guard ``feed``: planned ``parcel`` has found no clear release point for ``wait_s``."""
    if wait_s > limit_s:
        raise GuardError("feed", t, f"parcel {parcel} could not be released for {wait_s:.3f} s: its "
                         f"inlet point stays inside a blade or another particle; move the feed "
                         f"(feed.inlet_gap_m, feed.feed_radius_m) or widen feed.feed_spread_m")


class PoolRanDry(GuardError):
    """Guard ``pool``: no pool body of size class ``size_class`` was free for a parcel."""

    def __init__(self, time_s: float, detail: str, *, size_class: int):
        super().__init__("pool", time_s, detail)
        self.size_class = size_class


def pool_guard(t: float, exhausted) -> PoolRanDry:
    """Guard ``pool``: the error to raise for :class:`~spreader_mj.sim.pool.PoolExhausted` ``exhausted``."""
    return PoolRanDry(t, str(exhausted), size_class=exhausted.size_class)


class PenetrationGuard:
    """Guard ``penetration``, and the deepest overlaps seen (``max_penetration_ratio`` into
    steel or the ground, ``max_squeeze_ratio`` between particles, each over the radius).

    :meth:`check` runs when the deepest contact's ``dist`` (a MuJoCo sensor) is
    below :attr:`trigger`: MuJoCo's dist never exceeds the true signed distance
    (tested), so a contact whose -dist is below its record times its radius can
    neither trip the guard nor raise the record, and only the others pay for
    measuring the overlap from the geometry (:meth:`overlaps`).
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, *, geom_to_slot: np.ndarray,
                 max_penetration_ratio: float, max_squeeze_ratio: float):
        self.m, self.d = model, data
        self.limits = (max_penetration_ratio, max_squeeze_ratio)
        self.geom_to_slot = geom_to_slot
        pool = geom_to_slot >= 0
        geom_radius = np.full(model.ngeom, np.inf)  # particles' radii, inf elsewhere
        geom_radius[pool] = model.geom_size[pool, 0]
        self.r_min = float(geom_radius.min()) if pool.any() else 0.0
        self._geom_radius_list, self._geom_slot_list = geom_radius.tolist(), geom_to_slot.tolist()
        self._geom_size, self._geom_type = model.geom_size, model.geom_type
        self._geom_xpos, self._geom_xmat = data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3)
        self.trigger = 0.0
        """Contacts with ``dist`` below this may beat a record (m, <= 0)."""
        self.max_penetration_ratio = 0.0
        self.max_squeeze_ratio = 0.0

    def check(self, t: float, slot_parcel: np.ndarray) -> LocalFailure | None:
        """Raise the records from MuJoCo's current contacts; return the particles of the contacts
        beyond their limits (of two particles the smaller), or None. ``slot_parcel`` (P,) names
        the parcel of each slot."""
        # Few contacts at a time and fewer deep: plain Python over them (docs/performance_notes.md)
        contact = self.d.contact  # arrays of the ncon contacts
        trigger = self.trigger
        dist = contact.dist.tolist()
        rows = [k for k, d in enumerate(dist) if d < trigger]
        if not rows:
            return None
        geom = contact.geom.tolist()
        radius, slot_of = self._geom_radius_list, self._geom_slot_list
        rec_sq, rec_pen = self.max_squeeze_ratio, self.max_penetration_ratio
        pairs, squeezes = [], []
        for (g0, g1), d in ((geom[k], dist[k]) for k in rows):
            squeeze = slot_of[g0] >= 0 and slot_of[g1] >= 0
            if -d > (rec_sq if squeeze else rec_pen) * min(radius[g0], radius[g1]):
                pairs.append((g0, g1))
                squeezes.append(squeeze)
        if not pairs:
            return None
        squeeze = np.array(squeezes)
        depth, ratio, part, other = self.overlaps(np.array(pairs))
        if squeeze.any():
            self.max_squeeze_ratio = max(self.max_squeeze_ratio, float(ratio[squeeze].max()))
        if not squeeze.all():
            self.max_penetration_ratio = max(self.max_penetration_ratio, float(ratio[~squeeze].max()))
        self.trigger = -min(self.max_penetration_ratio, self.max_squeeze_ratio) * self.r_min
        limit = np.where(squeeze, self.limits[1], self.limits[0])
        k = int(np.argmax(ratio - limit))
        if ratio[k] <= limit[k]:
            return None
        slot = self.geom_to_slot[part[k]]
        name = "solver.max_squeeze_ratio" if squeeze[k] else "solver.max_penetration_ratio"
        # Each offending particle once; squeezed, if it is both squeezed and sunk
        over = (ratio > limit).nonzero()[0]
        over = over[np.lexsort((~squeeze[over], self.geom_to_slot[part[over]]))]
        slots, first = np.unique(self.geom_to_slot[part[over]], return_index=True)
        return LocalFailure("penetration", slots, np.where(squeeze[over[first]], SQUEEZE, PENETRATION), t,
                            f"particle {slot_parcel[slot]} sank {ratio[k]:.2f} of its radius "
                            f"({1e3 * depth[k]:.2f} mm) into {self.m.geom(int(other[k])).name} "
                            f"(limit {name} = {limit[k]:g})")

    def overlaps(self, pairs: np.ndarray):
        """True overlap of each contact pair ``pairs`` (n, 2) geom ids (at least one a particle),
        from the geometry as MuJoCo last computed it.

        ``mjContact.dist`` is not the overlap for speculative contacts (they
        report a negative distance before the bodies touch), so the depth is
        recomputed from the sphere centre and the other geom's shape: sphere,
        box, cylinder or plane. Returns (depth_m (n,), depth / particle radius (n,),
        particle geom id (n,), other geom id (n,)); of two particles the smaller
        is the particle, the one whose radius scales the ratio.
        """
        # Array methods and ufuncs only, on views made once (docs/performance_notes.md)
        g0, g1 = pairs[:, 0], pairs[:, 1]
        slot_of, sizes = self.geom_to_slot, self._geom_size
        swap = (slot_of[g0] < 0) | ((slot_of[g1] >= 0) & (sizes[g1, 0] < sizes[g0, 0]))
        part = np.where(swap, g1, g0)
        other = np.where(swap, g0, g1)
        r = sizes[part, 0]
        local = in_axes(self._geom_xpos[part] - self._geom_xpos[other], self._geom_xmat[other])
        size = sizes[other]
        kind = self._geom_type[other]
        q = np.abs(local) - size
        cyl = kind == mujoco.mjtGeom.mjGEOM_CYLINDER
        if cyl.any():  # a cylinder's radial and axial excess
            q[cyl, 0] = np.hypot(local[cyl, 0], local[cyl, 1]) - size[cyl, 0]
            q[cyl, 1] = np.abs(local[cyl, 2]) - size[cyl, 1]
            q[cyl, 2] = -np.inf
        out = np.maximum(q, 0.0)
        sdf = np.sqrt((out * out).sum(axis=1)) + np.minimum(q.max(axis=1), 0.0)
        sdf = np.where(kind == mujoco.mjtGeom.mjGEOM_PLANE, local[:, 2], sdf)
        sphere = kind == mujoco.mjtGeom.mjGEOM_SPHERE
        depth = np.where(sphere, r + size[:, 0] - np.sqrt((local * local).sum(axis=1)), r - sdf)
        return depth, depth / r, part, other


class PlateFrames:
    """The G watched steel plates (disc plates and blades) of a scene, in their discs' rotating frames.

    A plate turns with its disc about the spin axis: a point's coordinates
    along the axis and in the disc plane, turned back by the disc's angle,
    are fixed in the disc (:meth:`in_disc`), and from those one product gives
    its coordinates in every plate's axes (:meth:`in_plates`) or its height
    above every plate's mid-plane (:meth:`heights`). So a look need not copy
    the plates' frames, and a round's looks are checked in a handful of array
    operations whatever the number of looks. Worked out once, from the model
    at ``qpos0``.

    Attributes:
      steel: (G,) geom ids, the plates and blades of each disc in turn (consecutive ids).
      is_box: (G,) boxes (blades) check their outline by |x|, |y|; cylinders (plates) by radius.
      half: (G, 3) half extents of each plate's bounding box in its own axes (a cylinder: radius in x and y).
    """

    def __init__(self, model: mujoco.MjModel, *, sides: tuple[int, ...], blades_per_disc: int):
        steel = []
        for s in sides:
            n = side_name(s)
            steel.append(model.geom(f"{n}_plate").id)
            steel += [model.geom(f"{n}_blade{k}").id for k in range(blades_per_disc)]
        self.steel = np.array(steel, int)
        self.is_box = model.geom_type[self.steel] == mujoco.mjtGeom.mjGEOM_BOX
        self.half = model.geom_size[self.steel].copy()
        self.half[~self.is_box, 1:] = model.geom_size[self.steel[~self.is_box]][:, [0, 1]]
        self.inv_half = 1.0 / self.half[:, :2]  # inside the outline: scaled max(|x|, |y|) or hypotenuse < 1
        self.sides = sides
        ref = mujoco.MjData(model)
        mujoco.mj_kinematics(model, ref)
        k, n_steel = len(sides), len(self.steel)
        self._axes_t = np.zeros((3, 3 * k))  # (x @ axes_t - axes_off)[3i:3i+3]: along side i's axis and in its plane
        self._axes_off = np.zeros(3 * k)
        self._spin0 = np.zeros(k)
        steel_side = np.zeros(n_steel, int)
        plates_m3 = np.zeros((n_steel, 3, 3))  # a plate's axes from its disc's fixed coordinates ...
        plates_b = np.zeros((n_steel, 3))  # ... local = disc @ m3 + b
        per_side = n_steel // k
        for i, side in enumerate(sides):
            jnt = model.joint(f"{side_name(side)}_spin").id
            axis, anchor = ref.xaxis[jnt], ref.xanchor[jnt]
            helper = np.eye(3)[int(np.argmin(np.abs(axis)))]
            e_v = helper - (helper @ axis) * axis
            e_v /= np.linalg.norm(e_v)
            basis = np.stack([axis, e_v, np.cross(axis, e_v)])  # rows
            self._axes_t[:, 3 * i:3 * i + 3] = basis.T
            self._axes_off[3 * i:3 * i + 3] = basis @ anchor
            self._spin0[i] = ref.qpos[model.jnt_qposadr[jnt]]
            for j in range(i * per_side, (i + 1) * per_side):
                rot = ref.geom_xmat[self.steel[j]].reshape(3, 3)  # columns: the plate's axes
                steel_side[j] = i
                plates_m3[j] = basis @ rot
                plates_b[j] = (anchor - ref.geom_xpos[self.steel[j]]) @ rot
        # Every plate's axes at once, (sides * 3, G * 3), a block per side:
        # local = disc.reshape(-1, sides * 3) @ plates_m + plates_b; the heights alone are
        # its z columns, plates_mz, less plates_bz.
        plates_m = np.zeros((3 * k, n_steel, 3))
        for j, i in enumerate(steel_side):
            plates_m[3 * i:3 * i + 3, j] = plates_m3[j]
        self.plates_mz = plates_m[:, :, 2].copy()
        self.plates_bz = -plates_b[:, 2]
        self.plates_m = plates_m.reshape(3 * k, 3 * n_steel)
        self.plates_b = plates_b.ravel()

    def in_disc(self, pos: np.ndarray, spin: np.ndarray) -> np.ndarray:
        """Coordinates of ``pos`` (S, N, 3) fixed in each disc, when the discs' angles are
        ``spin`` (S, sides): along the axis and in the plane turned back to the angle of
        ``qpos0``, (S, N, sides, 3)."""
        S, N = pos.shape[:2]
        c = (pos.reshape(S * N, 3) @ self._axes_t - self._axes_off).reshape(S, N, len(self.sides), 3)
        turn = (spin - self._spin0)[:, None, :]
        cos, sin = np.cos(turn), np.sin(turn)
        disc = np.empty_like(c)
        disc[..., 0] = c[..., 0]
        disc[..., 1] = cos * c[..., 1] + sin * c[..., 2]
        disc[..., 2] = cos * c[..., 2] - sin * c[..., 1]
        return disc

    def in_plates(self, disc: np.ndarray) -> np.ndarray:
        """Coordinates (M, G, 3) in every plate's axes (origin its centre) of points given fixed
        in the discs, ``disc`` (M, sides, 3) (from :meth:`in_disc`)."""
        return (disc.reshape(len(disc), -1) @ self.plates_m + self.plates_b).reshape(len(disc), -1, 3)

    def heights(self, disc: np.ndarray) -> np.ndarray:
        """Heights (M, G) above every plate's mid-plane (m) of points ``disc`` (M, sides, 3)
        fixed in the discs. (:class:`TunnellingGuard` compares ``disc @ plates_mz`` with
        ``plates_bz`` instead, which saves an array operation and gives the same sides.)"""
        return disc.reshape(len(disc), -1) @ self.plates_mz - self.plates_bz


class TunnellingGuard:
    """Guard ``tunnelling``: the looks of one round and their check.

    A *look* copies the disc angles and the watched centres out of ``qpos``
    into one compact row: qpos is in cache right after ``mj_step``, and the
    check at the round's end reads a few contiguous rows. Angles and centres
    are of the same instant (geom_xpos lags qpos by a step); the plates'
    frames follow from the angles (:class:`PlateFrames`). The stepper takes
    the looks itself, inline in its step loop, with ``qpos.take(look_index,
    out=look_rows[i])``, and counts them in :attr:`looks`.
    """

    def __init__(self, plates: PlateFrames, *, spin_qpos: np.ndarray, qpos_xyz: np.ndarray,
                 park_pos_m: np.ndarray | None, radius: np.ndarray, dt: float, max_looks: int,
                 speculative: bool):
        self.plates = plates
        # advise only what is not already on
        self.advice = "lower solver.timestep_s" + ("" if speculative else " or turn on contact.speculative")
        self.spin_qpos, self.qpos_xyz, self.park_pos_m = spin_qpos, qpos_xyz, park_pos_m
        self.radius, self.dt = radius, dt
        self._buffer = np.zeros((max_looks, len(spin_qpos) + 3 * len(radius)))
        self.look_index = spin_qpos.copy()  # the qpos each look gathers: angles, then centres
        self.look_rows = self._buffer[:, :len(self.look_index)]
        self.looks = 1
        self.watch = np.zeros(0, int)
        self.clock = (0.0, 1, 0)  # the round's start, steps between looks, steps: when look i was taken

    def begin_round(self, qpos: np.ndarray, watch: np.ndarray) -> None:
        """Watch slots ``watch`` this round and take its first look of ``qpos``."""
        self.watch = watch
        self.look_index = np.concatenate([self.spin_qpos, self.qpos_xyz[watch].ravel()])
        self.look_rows = self._buffer[:, :len(self.look_index)]
        qpos.take(self.look_index, out=self.look_rows[0])
        self.looks = 1

    def check(self, slot_parcel: np.ndarray, m: mujoco.MjModel) -> LocalFailure | None:
        """Check the round's looks (``slot_parcel`` (P,) and ``m`` name the culprit). Slots parked
        during the round (``slot_parcel`` -1: removed by another guard) are left out: their
        last looks are at the park."""
        n = self.looks
        if len(self.watch) and n > 1:
            return self.check_looks(self.look_rows[:n], self.watch, clock=self.clock, slot_parcel=slot_parcel, m=m)
        return None

    def check_looks(self, looks: np.ndarray, watch: np.ndarray, *, clock: tuple, slot_parcel: np.ndarray,
                    m: mujoco.MjModel) -> LocalFailure | None:
        """A centre that changed sides of a steel plate's mid-plane between two looks, along a
        chord that meets the plate inside its outline, tunnelled: return those particles, each
        with its first crossing's time, place and speed, or None.

        ``looks`` (S, sides + 3 W): per look the disc angles (rad), then the centres
        (qpos, m) of slots ``watch`` (W,); ``clock`` (round start s, steps between looks,
        steps in the round) times the looks. Side changes are common (a blade's plane
        sweeps the whole face); only they pay for the chord test.
        """
        n, k = len(looks), len(self.plates.sides)
        pos = looks[:, k:].reshape(n, len(watch), 3)
        if self.park_pos_m is not None:
            pos = pos + self.park_pos_m[watch]
        disc = self.plates.in_disc(pos, looks[:, :k])
        height = disc.reshape(-1, disc.shape[2] * 3) @ self.plates.plates_mz  # above each mid-plane, less its offset
        side = (height > self.plates.plates_bz).reshape(n, len(watch), -1)
        flipped = (side[1:] != side[:-1]).ravel().nonzero()[0]
        if len(flipped):
            s, a, g = np.unravel_index(flipped, (n - 1,) + side.shape[1:])
            return self._check_crossings(s, a, g, pos, disc, watch, clock, slot_parcel, m)
        return None

    def _check_crossings(self, s, a, g, pos, disc, watch, clock, slot_parcel, m) -> LocalFailure | None:
        """Side changes (K,) between looks ``s`` and ``s + 1`` of watched row ``a`` and plate ``g``;
        ``pos`` (S, N, 3) the watched centres at each look, ``disc`` (S, N, sides, 3) fixed in the discs."""
        K = len(g)
        plates = self.plates
        # the K centres before and after, in every plate's axes; then each in its own plate's
        ends = disc[s + _THIS_AND_NEXT, a].reshape(2 * K, -1) @ plates.plates_m + plates.plates_b
        ends = ends.reshape(2, K, -1, 3)[:, np.arange(K), g]  # (2, K, 3)
        before, after = ends[0], ends[1]
        frac = before[:, 2] / (before[:, 2] - after[:, 2])
        cross = np.abs(before[:, :2] + frac[:, None] * (after[:, :2] - before[:, :2])) * plates.inv_half[g]
        through = (np.where(plates.is_box[g], cross.max(axis=1), (cross * cross).sum(axis=1)) < 1.0)
        through = (through & (slot_parcel[watch[a]] >= 0)).nonzero()[0]
        if not len(through):
            return None
        # each particle's first crossing (flipped, and so through, runs look by look)
        _, first = np.unique(a[through], return_index=True)
        rows = through[first]
        k = int(through[0])
        slot = watch[a[k]]
        t0, every, steps = clock
        look_t = lambda i: t0 + self.dt * np.minimum(i * every, steps)  # noqa: E731  when look i was taken
        sr, ar = s[rows], a[rows]
        start, end = pos[sr, ar], pos[sr + 1, ar]
        t_start, t_end = look_t(sr), look_t(sr + 1)
        f = frac[rows, None]
        return LocalFailure("tunnelling", watch[ar], np.full(len(rows), TUNNELLING), t_start + frac[rows] * (t_end - t_start),
                            f"particle {slot_parcel[slot]} (d = {2e3 * self.radius[slot]:.2f} mm) passed "
                            f"through {m.geom(plates.steel[g[k]]).name} near "
                            f"{np.round(pos[s[k] + 1, a[k]], 4).tolist()} m; {self.advice}",
                            pos_m=start + f * (end - start),
                            speed_mps=np.linalg.norm(end - start, axis=1) / (t_end - t_start))
