"""The particle pool in MuJoCo: free slots, the bodies' state, placing and parking them.

A scene is compiled with a fixed pool of particle bodies
(:class:`~spreader_mj.machine.model.Pool`). A *slot* is the index of one pool
body. A slot is *in the scene* while it carries a parcel and *parked* otherwise:
parked bodies sit apart from everything, float (gravity compensated) and have
their explicit contact pairs pointed away from the steel, so MuJoCo lets them
sleep and skips their pairs.
"""

from __future__ import annotations

import mujoco
import numpy as np

from spreader_mj.machine.model import Pool


class PoolExhausted(RuntimeError):
    """More parcels alive at once than the pool holds: none of ``size_class`` is free."""

    def __init__(self, message: str, *, size_class: int):
        super().__init__(message)
        self.size_class = size_class


class PoolSlots:
    """Free-slot bookkeeping of a :class:`~spreader_mj.machine.model.Pool`, per (disc, size class).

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
                f"raise feed.pool_size or lower feed.parcels_per_second", size_class=size_class)
        return free.pop()

    def give(self, slots) -> None:
        for slot in np.asarray(slots).ravel().tolist():
            self._free[self._key[slot]].append(slot)

    @property
    def free_count(self) -> int:
        return sum(len(v) for v in self._free.values())


def _pool_pairs(model: mujoco.MjModel, geom: np.ndarray, geom_to_slot: np.ndarray):
    """The pool's explicit contact pairs as built, as parked, and per slot.

    MuJoCo evaluates every explicit pair each step unless neither body is
    awake, and the pool's particle-steel pairs cost more than the particles
    (docs/performance_notes.md). A parked body's pairs are pointed at it and
    the next pool body (parked far apart: never in contact, skipped once both
    sleep) and restored on release.

    Returns (built (npair, 2) geom ids, parked (npair, 2) geom ids, (P, K)
    pair rows of each slot). Every pool body has the same K pairs (with its
    disc's or the unit's steel).
    """
    size = len(geom)
    owner = np.maximum(geom_to_slot[model.pair_geom1], geom_to_slot[model.pair_geom2])
    built = np.stack([model.pair_geom1, model.pair_geom2], axis=1)
    parked = built.copy()
    mine = owner >= 0
    if size > 1:  # a lone body would be paired with itself, which MuJoCo collides
        parked[mine] = np.stack([geom[owner[mine]], geom[(owner[mine] + 1) % size]], axis=1)
    counts = np.bincount(owner[mine], minlength=size)
    if size and (counts != counts[0]).any():
        raise ValueError("every pool body must have the same number of explicit contact pairs")
    rows = np.flatnonzero(mine)[np.argsort(owner[mine], kind="stable")]
    return built, parked, rows.reshape(size, -1) if size else np.zeros((0, 0), int)


class PoolBodies:
    """The pool's P bodies in one compiled scene: where their state lives, and placing and parking them.

    Attributes (length P unless said otherwise):
      body, geom: MuJoCo ids of each slot's body and sphere.
      radius: sphere radius (m).
      mass: body mass (kg).
      free: whether the bodies have free joints (else three slide joints, as
        the point-mass particle scene builds; then positions are offsets from
        ``pool.park_pos_m``).
      qpos_xyz, qvel_xyz: (P, 3) addresses of each body's position in ``qpos``
        and linear velocity in ``qvel``.
      geom_to_slot: (ngeom,) the slot of each geom, -1 for geoms not in the pool.
      built_pairs: (npair, 2) the explicit contact pairs' geoms as compiled.
      slots: the free slots (:class:`PoolSlots`).
    Every body starts parked.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, pool: Pool):
        self.pool = pool
        names = [f"particle_{i}" for i in range(pool.size)]
        self.body = np.array([model.body(n).id for n in names], int)
        self.geom = np.array([model.geom(n).id for n in names], int)
        jnt = model.body_jntadr[self.body]
        qadr, vadr = model.jnt_qposadr[jnt], model.jnt_dofadr[jnt]
        self.free = model.jnt_type[jnt[0]] == mujoco.mjtJoint.mjJNT_FREE if pool.size else True
        self.qpos_xyz = qadr[:, None] + np.arange(3)
        self.qvel_xyz = vadr[:, None] + np.arange(3)
        self._qpos_quat = qadr[:, None] + np.arange(3, 7)
        self._qvel_dofs = vadr[:, None] + np.arange(6 if self.free else 3)
        self.radius = pool.diameter_m / 2
        self.mass = model.body_mass[self.body]
        self.geom_to_slot = np.full(model.ngeom, -1, int)
        self.geom_to_slot[self.geom] = np.arange(pool.size)
        self.slots = PoolSlots(pool)
        # MjData's and MjModel's buffers, allocated once with them: no attribute lookups per call
        self._qpos, self._qvel, self._xfrc = data.qpos, data.qvel, data.xfrc_applied
        self._gravcomp, self._pair_geom1, self._pair_geom2 = model.body_gravcomp, model.pair_geom1, model.pair_geom2
        self.built_pairs, self._parked_pairs, self._slot_pairs = _pool_pairs(model, self.geom, self.geom_to_slot)
        self._point_pairs(np.arange(pool.size), self._parked_pairs)

    def positions(self, slots: np.ndarray) -> np.ndarray:
        """(n, 3) world positions (m) of slots ``slots`` (n,)."""
        q = self._qpos[self.qpos_xyz[slots]]
        return q if self.free else q + self.pool.park_pos_m[slots]

    def velocities(self, slots: np.ndarray) -> np.ndarray:
        """(n, 3) world velocities (m/s) of slots ``slots`` (n,)."""
        return self._qvel[self.qvel_xyz[slots]]

    def angular_velocities(self, slots: np.ndarray) -> np.ndarray:
        """(n, 3) angular velocities (rad/s) of slots ``slots`` (n,); zero for point masses."""
        if not self.free:
            return np.zeros((len(slots), 3))
        return self._qvel[self.qvel_xyz[slots] + 3]

    def pair_rows(self, slot: int) -> np.ndarray:
        """(K,) rows of ``model.pair_geom1/2`` that belong to ``slot``'s body."""
        return self._slot_pairs[slot]

    def place(self, slots: np.ndarray, pos: np.ndarray, vel: np.ndarray, angvel: np.ndarray | None) -> None:
        """Put bodies ``slots`` (n,) in the scene: ``pos``, ``vel``, ``angvel`` (n, 3) or None (no spin)."""
        self._gravcomp[self.body[slots]] = 0.0
        self._point_pairs(slots, self.built_pairs)
        if self.free:
            self._qpos[self.qpos_xyz[slots]] = pos
            self._qpos[self._qpos_quat[slots]] = (1.0, 0.0, 0.0, 0.0)
            self._qvel[self.qvel_xyz[slots]] = vel
            self._qvel[self.qvel_xyz[slots] + 3] = 0.0 if angvel is None else angvel
        else:
            self._qpos[self.qpos_xyz[slots]] = pos - self.pool.park_pos_m[slots]
            self._qvel[self.qvel_xyz[slots]] = vel

    def park(self, slots: np.ndarray) -> None:
        """Take bodies ``slots`` (n,) out of the scene and free their slots."""
        self._qpos[self.qpos_xyz[slots]] = self.pool.park_pos_m[slots] if self.free else 0.0
        self._qvel[self._qvel_dofs[slots]] = 0.0
        body = self.body[slots]
        self._gravcomp[body] = 1.0
        self._xfrc[body] = 0.0
        self._point_pairs(slots, self._parked_pairs)
        self.slots.give(slots)

    def _point_pairs(self, slots: np.ndarray, geoms: np.ndarray) -> None:
        rows = self._slot_pairs[slots].ravel()
        self._pair_geom1[rows] = geoms[rows, 0]
        self._pair_geom2[rows] = geoms[rows, 1]
