"""Driving the plans in the harness: per-run drive metrics, stiffness sweeps, Fig. 4 and Fig. 6 figures.

The paper drove its plans in BeamNG.tech (commercial, not runnable here); these use the kinematic
simulation of :mod:`compare.sim` instead, which the figure titles say.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from compare.records import atomic_path
from compare.sim import (
    COMFORT_ZONES,
    PAPER_COMFORT_BOUND,
    STIFFNESS_LEVELS,
    AccelerationBands,
    DriveResult,
    FollowerConfig,
    VehicleParams,
    drive_plan,
)

# The paper's driving numbers (METHOD.md), drawn as reference marks.
PAPER_FOLLOWING_ERROR = {1.0: 0.67, 0.2: 2.5}  # m, max following error per stiffness
PAPER_MAX_ACCEL = {1.0: 4.5}  # m/s^2, max longitudinal acceleration at stiffness 1.0
PAPER_MAX_BRAKING = -7.5  # m/s^2
PAPER_SHARE_BELOW_3P5 = 0.896

_ZONE_COLOURS = {"comfort": "#d9f0d3", "normal": "#fff3c4", "aggressive": "#f7d4d4"}


def json_safe(metrics: dict) -> dict:
    """Metrics with numpy scalars as floats and non-finite floats as None (JSON has no inf/nan)."""
    out = {}
    for key, value in metrics.items():
        if isinstance(value, bool | str) or value is None or isinstance(value, dict):
            out[key] = value
        else:
            v = float(value)
            out[key] = v if math.isfinite(v) else None
    return out


def drive_run(
    scenario,
    traj,
    stiffness: float = 1.0,
    vehicle: VehicleParams | None = None,
    follower: FollowerConfig | None = None,
) -> tuple[DriveResult, dict]:
    """Drive one run's planned trajectory; returns (drive, JSON-ready metrics).

    Metric keys: those of :func:`compare.sim.drive_metrics` (max_accel, max_braking,
    max_abs_lateral, max_resultant, share_resultant_below_3p5, share_longitudinal_below_3p5,
    zone_comfort/normal/aggressive, style_light_rail_transit/defensive/assertive,
    max_following_error, mean_following_error, max_jerk, stiffness, duration) plus collision_free,
    min_clearance_moving (m) and first_collision (dict or None) of the driven path. ``vehicle`` /
    ``follower``: None takes the defaults of :mod:`compare.sim`.
    """
    drive, metrics = drive_plan(scenario, traj, stiffness=stiffness, vehicle=vehicle or VehicleParams(),
                                follower=follower or FollowerConfig())
    return drive, json_safe(metrics)


def stiffness_sweep(
    scenario,
    traj,
    levels: tuple[float, ...] = STIFFNESS_LEVELS,
    vehicle: VehicleParams | None = None,
    follower: FollowerConfig | None = None,
) -> dict[float, tuple[DriveResult, dict]]:
    """:func:`drive_run` at every control stiffness in ``levels``."""
    return {s: drive_run(scenario, traj, s, vehicle, follower) for s in levels}


def _zone_spans(zones: AccelerationBands, limit: float) -> list[tuple[str, float, float]]:
    spans, lower = [], 0.0
    for band in zones.bands:
        spans.append((band.label, lower, min(band.upper, limit)))
        lower = band.upper
        if lower >= limit:
            break
    return spans


def plot_acceleration_distribution(
    drives: dict[str, DriveResult | list[DriveResult]],
    path,
    zones: AccelerationBands = COMFORT_ZONES,
    title: str | None = None,
    max_points: int = 4000,
) -> Path:
    """Fig. 4-like scatter of lateral (x) against longitudinal (y) seat acceleration, m/s^2.

    ``drives`` maps a label (a method) to one drive or a list of drives (its seeds), drawn in one
    colour; the legend gives each label's share of time with |longitudinal| and with the resultant
    below 3.5 m/s^2, over all its drives. The comfort zones are shaded as bands of |longitudinal| (the
    paper's measure) and labelled; the resultant 3.5 m/s^2 circle is dashed. At most ``max_points``
    samples per drive are drawn (evenly spaced in time). Writes a PNG to ``path`` and returns it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = {k: (v if isinstance(v, list) else [v]) for k, v in drives.items()}
    groups = {k: v for k, v in groups.items() if v}
    if not groups:
        raise ValueError("plot_acceleration_distribution needs at least one drive")
    every = [d for ds in groups.values() for d in ds]
    peak = max(max(np.max(np.abs(d.accel_long)), np.max(np.abs(d.accel_lat))) for d in every)
    limit = max(5.0, 1.15 * float(peak))
    fig, ax = plt.subplots(figsize=(10.5, 7.0))
    for label, lo, hi in _zone_spans(zones, limit):
        colour = _ZONE_COLOURS.get(label, "#eeeeee")
        for sign in (1.0, -1.0):
            ax.axhspan(sign * lo, sign * hi, color=colour, zorder=0, lw=0)
        ax.text(limit * 0.97, 0.5 * (lo + hi), f"{label}\n|a_long| < {hi:g} m/s$^2$" if hi < limit else label,
                ha="right", va="center", fontsize=8, color="0.3")
    phi = np.linspace(0.0, 2.0 * np.pi, 200)
    ax.plot(PAPER_COMFORT_BOUND * np.cos(phi), PAPER_COMFORT_BOUND * np.sin(phi), "k--", lw=1,
            label=f"resultant {PAPER_COMFORT_BOUND} m/s$^2$")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, ds) in enumerate(groups.items()):
        lon = np.concatenate([d.accel_long for d in ds])
        lat = np.concatenate([d.accel_lat for d in ds])
        below = float(np.mean(np.abs(lon) < PAPER_COMFORT_BOUND))
        below_res = float(np.mean(np.hypot(lon, lat) < PAPER_COMFORT_BOUND))
        text = (f"{name} ({len(ds)} drive{'s' * (len(ds) > 1)}): {100 * below:.1f} % |a_long|, "
                f"{100 * below_res:.1f} % resultant < {PAPER_COMFORT_BOUND}")
        for j, d in enumerate(ds):
            step = max(1, d.t.size // max_points)
            ax.scatter(d.accel_lat[::step], d.accel_long[::step], s=4, alpha=0.45,
                       color=colours[i % len(colours)], label=text if j == 0 else None)
    ax.set_xlim(-limit, limit)
    ax.set_ylim(-limit, limit)
    ax.set_aspect("equal")
    ax.set_xlabel("lateral acceleration at the driver's seat, m/s$^2$ (left +)")
    ax.set_ylabel("longitudinal acceleration at the driver's seat, m/s$^2$ (braking -)")
    heading = title or "Accelerations while driving the plans"
    ax.set_title(f"{heading}\n(kinematic bicycle simulation, not BeamNG)")
    ax.grid(True, lw=0.3)
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, markerscale=3, borderaxespad=0)
    fig.text(0.01, 0.01, "zone bounds other than 3.5 m/s$^2$ are assumptions (see compare.sim)",
             fontsize=7, color="0.4")
    fig.tight_layout()
    return _save(fig, path)


def plot_stiffness(rows: dict[float, dict], path, title: str | None = None) -> Path:
    """Fig. 6-like: following error (left) and accelerations (right) against control stiffness.

    ``rows`` maps stiffness to a drive metrics dict (as from :func:`drive_run`). The paper's
    numbers are drawn as black crosses. Writes a PNG to ``path`` and returns it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not rows:
        raise ValueError("plot_stiffness needs at least one stiffness row")
    s = np.array(sorted(rows))
    get = lambda key: np.array([rows[k][key] for k in s], dtype=float)  # noqa: E731
    fig, (ax_e, ax_a) = plt.subplots(1, 2, figsize=(11, 4.5))
    ax_e.plot(s, get("max_following_error"), "o-", label="max (simulated)")
    ax_e.plot(s, get("mean_following_error"), "s--", label="mean (simulated)")
    ax_e.plot(list(PAPER_FOLLOWING_ERROR), list(PAPER_FOLLOWING_ERROR.values()), "kx", ms=10, mew=2,
              label="paper, max (BeamNG)")
    ax_e.set_yscale("log")
    ax_e.set_xlabel("control stiffness (brake multiplier; throttle per Table II)")
    ax_e.set_ylabel("trajectory following error, m")
    ax_e.set_title("Following error")
    ax_a.plot(s, get("max_accel"), "o-", label="max longitudinal")
    ax_a.plot(s, -get("max_braking"), "v-", label="max braking (magnitude)")
    ax_a.plot(s, get("max_abs_lateral"), "^-", label="max |lateral|")
    ax_a.plot(list(PAPER_MAX_ACCEL), list(PAPER_MAX_ACCEL.values()), "kx", ms=10, mew=2,
              label="paper, max longitudinal")
    ax_a.set_xlabel("control stiffness (brake multiplier; throttle per Table II)")
    ax_a.set_ylabel("acceleration at the driver's seat, m/s$^2$")
    ax_a.set_title("Accelerations")
    for ax in (ax_e, ax_a):
        ax.grid(True, lw=0.3, which="both")
        ax.legend(fontsize=8)
        ax.set_xticks(s)
    fig.suptitle(f"{title or 'Control stiffness sensitivity'}\n(kinematic bicycle simulation, not BeamNG)")
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path) -> Path:
    import matplotlib.pyplot as plt

    try:
        with atomic_path(path) as tmp:  # an interrupted save leaves no truncated image
            fig.savefig(tmp, dpi=120)
    finally:
        plt.close(fig)
    return Path(path)
