"""The SPEC's frames (§2) as plain functions over angles.

Disc axes x′ (spin axis, out of the bladed face into the gap), y′ (= world y)
and z′ (up the disc); blade axes x″ = x′, y″ (direction of blade motion) and
z″ (radially out along the root line). Every function returns world-frame
unit vectors as rows, so ``axes @ v_world`` gives components in that frame
and ``axes.T @ v_local`` gives world vectors back. No handedness is implied:
the +x disc's (x′, y′, z′) is left-handed, its mirror image right-handed.

``side`` is +1 for the +x disc (``disc_px``) and -1 for the -x disc (``disc_nx``).
"""

from __future__ import annotations

import numpy as np

SIDES = {"px": 1, "nx": -1}


def _check_side(side: int) -> None:
    if side not in (1, -1):
        raise ValueError(f"side must be +1 (disc_px) or -1 (disc_nx), got {side!r}")


def disc_centre(*, side: int, spacing_m: float) -> np.ndarray:
    """World position of a disc centre (on its bladed face), shape (3,)."""
    _check_side(side)
    return np.array([side * spacing_m / 2.0, 0.0, 0.0])


def disc_axes(*, side: int, tilt_rad: float) -> np.ndarray:
    """Rows x′, y′, z′ of a disc in world coordinates, shape (3, 3)."""
    _check_side(side)
    s, c = np.sin(tilt_rad), np.cos(tilt_rad)
    return np.array([[-side * s, 0.0, c], [0.0, 1.0, 0.0], [side * c, 0.0, s]])


def spin_vector(*, side: int, tilt_rad: float, omega_radps: float) -> np.ndarray:
    """Angular velocity of a disc (world), shape (3,).

    The sense makes blades move upward on the far (-y) side, so φ decreases at
    rate ω on both discs and the two discs counter-rotate.
    """
    return side * omega_radps * disc_axes(side=side, tilt_rad=tilt_rad)[0]


def face_direction(*, side: int, tilt_rad: float, phi_rad) -> np.ndarray:
    """Unit vector(s) in the disc plane at angle φ from z′ toward -y, shape (..., 3)."""
    ax = disc_axes(side=side, tilt_rad=tilt_rad)
    phi = np.asarray(phi_rad, dtype=float)[..., None]
    return np.cos(phi) * ax[2] - np.sin(phi) * ax[1]


def blade_axes(*, side: int, tilt_rad: float, phi_rad: float) -> np.ndarray:
    """Rows x″, y″, z″ of a blade at face angle φ, world coordinates, shape (3, 3)."""
    ax = disc_axes(side=side, tilt_rad=tilt_rad)
    z2 = np.cos(phi_rad) * ax[2] - np.sin(phi_rad) * ax[1]
    y2 = np.sin(phi_rad) * ax[2] + np.cos(phi_rad) * ax[1]
    return np.array([ax[0], y2, z2])


def blade_normal(tau_rad: float) -> np.ndarray:
    """Working-side unit normal of a blade in blade axes: (cos τ, sin τ, 0)."""
    return np.array([np.cos(tau_rad), np.sin(tau_rad), 0.0])


def blade_up(tau_rad: float) -> np.ndarray:
    """Unit vector up the blade plane, away from the face, in blade axes.

    (sin τ, -cos τ, 0): for τ < 90° the free edge trails the root.
    """
    return np.array([np.sin(tau_rad), -np.cos(tau_rad), 0.0])
