"""``pattern.png``: the figure of a :class:`~spreader_mj.measure.pattern.SpreadPattern`.

Four panels: the deposit map on the field seen from above (travel up the
page), the transverse distribution with its trays on the same y axis beneath
it, CV against working width with the limits marked, and the overlapped tray
readings at the working width of the first limit.
"""

from __future__ import annotations

import io

import numpy as np

from spreader_mj.measure.pattern import (KG_PER_M2_TO_KG_PER_HA as HA, RACETRACK, TO_AND_FRO, SpreadPattern,
                                         limit_key, overlapped_readings)

_COLOURS = {TO_AND_FRO: "tab:blue", RACETRACK: "tab:orange"}


def _overlap_width(sp: SpreadPattern, driving: str) -> tuple[float, str]:
    """The width to show the overlapped field at: the first limit's working width, else the least CV's."""
    at = sp.at_limits(driving)[limit_key(sp.limits_pct[0])]
    if at["working_width_m"] is not None:
        return at["working_width_m"], f"W = {at['working_width_m']:g} m (CV ≤ {sp.limits_pct[0]:g} %)"
    w = float(sp.widths_m[int(np.argmin(sp.cv_pct[driving]))])
    return w, f"W = {w:g} m (least CV; none ≤ {sp.limits_pct[0]:g} %)"


def pattern_png(sp: SpreadPattern, *, title: str = "") -> bytes:
    """The figure as PNG bytes (matplotlib, Agg)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = sp.pattern
    xe, ye = sp.map_x_edges_m, sp.map_y_edges_m
    t = sp.trays
    lo = min(float(ye[0]), float(t.from_m[0]), 0.0) - 0.5
    hi = max(float(ye[-1]), float(t.to_m[-1])) + 0.5
    # The map is drawn as seen from above with the travel up the page, so y (the throw
    # side, the machine's right) runs to the right and shares its axis with the
    # transverse distribution beneath; its height follows the field's true proportions.
    width_in = 13.0 * (0.9 - 0.125)  # the axes' width at matplotlib's default margins
    map_in = min(max(width_in * (xe[-1] - xe[0]) / (hi - lo), 1.2), 6.0)
    rows_in = (map_in, 2.4, 3.2)
    gap_in, top_in, bottom_in = 1.0, 0.8, 0.6
    height_in = sum(rows_in) + 2 * gap_in + top_in + bottom_in
    fig = plt.figure(figsize=(13.0, height_in))
    grid = fig.add_gridspec(3, 2, height_ratios=rows_in, hspace=gap_in / np.mean(rows_in), wspace=0.22,
                            top=1 - top_in / height_in, bottom=bottom_in / height_in)

    ax = fig.add_subplot(grid[0, :])
    shown = np.ma.masked_equal(sp.map_kgpm2 * HA, 0.0)
    mesh = ax.pcolormesh(ye, xe, shown, cmap="viridis", shading="flat")
    # beside the axes, not taking their width, so that the map's y lines up with the distribution's
    fig.colorbar(mesh, cax=ax.inset_axes([1.005, 0.0, 0.012, 1.0]), label="deposit (kg/ha)")
    ax.axvline(0.0, color="k", lw=0.8, ls="--")
    span = xe[-1] - xe[0]
    ax.annotate("travel", xy=(0.0, xe[0] + 0.1 * span), xytext=(0.0, xe[0] + 0.6 * span), ha="center",
                fontsize=8, arrowprops=dict(arrowstyle="->", color="k"), bbox=dict(fc="w", ec="none", pad=1))
    ax.set_xlim(lo, hi)
    ax.set_ylim(xe[-1], xe[0])  # -x (the travel direction) up
    ax.set_aspect("equal")
    ax.set_ylabel("field x (m)")
    ax.set_title(f"Deposit map, seen from above: parcels fed {sp.window_s[0]:g}-{sp.window_s[1]:g} s "
                 f"({sp.parcels}, both discs) on {sp.track_length_m:.1f} m of track, {p.map_cell_m:g} m cells; "
                 f"the machine drives up the page along y = 0, throwing to its right", fontsize=9)

    ax = fig.add_subplot(grid[1, :])
    ax.bar(t.centre_m, t.deposit_kgpm2 * HA, width=t.to_m - t.from_m, color="0.8", edgecolor="0.5", lw=0.5,
           label=f"trays {p.tray_width_m:g} m wide every {p.tray_spacing_m:g} m")
    ax.stairs(sp.transverse_kgpm2 * HA, sp.bin_edges_m, color="tab:green", lw=1.0,
              label=f"strips of {p.bin_m:g} m")
    ax.axvline(0.0, color="k", lw=0.8, ls="--")
    ax.set_xlim(lo, hi)
    ax.set_xlabel("y across the track (m; 0: the machine's centre plane)")
    ax.set_ylabel("deposit of one pass (kg/ha)")
    ax.set_title(f"Transverse distribution at {sp.travel_speed_mps:g} m/s: {sp.mass_rate_kgps:.2f} kg/s "
                 f"landed (set {sp.set_feed_rate_kgps:g} kg/s)", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(grid[2, 0])
    for driving, cv in sp.cv_pct.items():
        c = _COLOURS[driving]
        ax.plot(sp.widths_m, cv, color=c, marker=".", label=driving)
        ax.plot(sp.widths_m, sp.cv_sampling_pct[driving], color=c, ls=":", lw=1.0,
                label=f"{driving}: parcel sampling part")
        for limit in sp.limits_pct:
            w = sp.at_limits(driving)[limit_key(limit)]["working_width_m"]
            if w is not None:
                ax.plot([w], [limit], marker="v", color=c, ms=8)
                ax.annotate(f"{w:g} m", (w, limit), textcoords="offset points", xytext=(4, 6), fontsize=8, color=c)
    for limit in sp.limits_pct:
        ax.axhline(limit, color="r", lw=0.8, ls="--")
        ax.text(sp.widths_m[-1], limit, f"CV limit {limit:g} % ", color="r", fontsize=8, va="bottom", ha="right")
    top = max(float(np.nanmax(np.where(np.isfinite(cv), cv, np.nan))) for cv in sp.cv_pct.values())
    ax.set_ylim(0, min(max(2 * max(sp.limits_pct), 1.05 * top), 150))
    ax.set_xlabel("working width W (m)")
    ax.set_ylabel("CV of the overlapped tray readings (%)")
    ax.set_title("CV against working width (▼: largest W at each limit)", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)

    ax = fig.add_subplot(grid[2, 1])
    for driving in sp.cv_pct:
        w, label = _overlap_width(sp, driving)
        n = max(int(round(w / p.tray_spacing_m)), 1)
        reading = overlapped_readings(y_m=sp.field_xy_m[:, 1], weight=sp.mass_kg, width_m=w, driving=driving,
                                      tray_width_m=p.tray_width_m, tray_spacing_m=p.tray_spacing_m)
        tray = p.tray_width_m * (w / n) / p.tray_spacing_m
        ax.stairs(reading / (sp.track_length_m * tray) * HA, np.linspace(0.0, w, n + 1), baseline=None, color=_COLOURS[driving],
                  label=f"{driving}, {label}")
        ax.axhline(sp.application_rate_kgpha(w), color=_COLOURS[driving], lw=0.8, ls="--",
                   label=f"{driving}: mean application rate")
    ax.set_xlabel("y across one bout (m; 0: a tramline)")
    ax.set_ylim(bottom=0.0)  # from zero, so that the unevenness reads at its true size
    ax.set_ylabel("deposit per tray (kg/ha)")
    ax.set_title("Overlapped bouts over one bout's width: racetrack, tramlines W apart;\n"
                 "to-and-fro, each tramline driven out and back, tramlines 2W apart", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)

    if title:
        fig.suptitle(title, fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()
