"""The paper's flight figures (Section IV, Fig. 6-8) from a run directory's data.

Figures are built on :class:`matplotlib.figure.Figure` directly, never through pyplot: no
global backend switch, no display needed, no figure registry to leak from (a console that
reports many runs would otherwise accumulate open figures). Saving as PNG uses Agg.

Every artist a test or a reader may want to find carries a ``gid``: ``track-<sysid>``,
``vl``, ``waypoint``, ``wp0``, ``beacon``, ``waiting-circle``, ``phase-mark-<sysid>``,
``real-<sysid>``, ``desired-<sysid>``, ``potential-<sysid>``, ``ustar-<phase>``,
``transition-<phase>``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from gcs.report import RunData

# A truth sample further than this from any tick has no VL to compare with (agent down,
# log gap): interpolating across the gap would draw a distance nobody computed.
MAX_TICK_GAP_S = 1.0
DPI = 110


def _colour(k: int) -> str:
    return f"C{k % 10}"


def _mark_transitions(ax: Axes, transitions: dict[int, float], label_y: float | None = None) -> None:
    for p, t in sorted(transitions.items()):
        ax.axvline(t, color="0.5", lw=0.8, ls=":", gid=f"transition-{p}")
        if label_y is not None:
            ax.text(t, label_y, f" {p}", color="0.35", fontsize=8, va="top", transform=ax.get_xaxis_transform())


def _mark_link_faults(ax: Axes, data: RunData) -> None:
    """Shade every partition, cut and outage of the run (report.json ``link_faults``)."""
    for i, w in enumerate(data.report.get("link_faults") or []):
        ax.axvspan(float(w["start"]), float(w["end"]), color="C3", alpha=0.12, lw=0, gid=f"link-fault-{i}",
                   label=f"{w['kind']} {w['spec']}")


def _empty_note(ax: Axes, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what}", ha="center", va="center", color="0.5", transform=ax.transAxes)


def vl_track(data: RunData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times and the team's VL position (east, north): at each tick time, the mean over the agents.

    Each agent computes the VL from its own view of the team; they agree to within the state
    latency, so the mean is the VL a reader means, and it survives any one agent going silent.
    """
    tk = data.ticks
    if not tk or not len(tk["t"]):
        return np.zeros(0), np.zeros(0), np.zeros(0)
    ok = np.isfinite(tk["vl_x"]) & np.isfinite(tk["vl_y"])
    # Ticks are 10 Hz; daemons' clocks are not aligned to the sample, so bin on 0.1 s.
    key = np.round(tk["t"][ok] * 10.0).astype(np.int64)
    uniq, inv = np.unique(key, return_inverse=True)
    cnt = np.bincount(inv)
    ex = np.bincount(inv, weights=tk["vl_x"][ok]) / cnt
    ny = np.bincount(inv, weights=tk["vl_y"][ok]) / cnt
    return uniq / 10.0, ex, ny


def distance_to_vl(data: RunData, sysid: int) -> tuple[np.ndarray, np.ndarray]:
    """Times and the real distance (m) from the agent's TRUE position to the VL it computed.

    The VL comes from the ticks and is interpolated onto the truth times; truth samples with no
    tick within :data:`MAX_TICK_GAP_S` are NaN.
    """
    tr = data.truth.get(sysid)
    tk = data.ticks_of(sysid)
    if tr is None or not len(tr):
        return np.zeros(0), np.zeros(0)
    t = tr[:, 0]
    ok = np.isfinite(tk["vl_x"]) & np.isfinite(tk["vl_y"])
    tt, vx, vy = tk["t"][ok], tk["vl_x"][ok], tk["vl_y"][ok]
    if not len(tt):
        return t, np.full(len(t), np.nan)
    ex = np.interp(t, tt, vx)
    ny = np.interp(t, tt, vy)
    i = np.searchsorted(tt, t)
    before, after = tt[np.clip(i - 1, 0, len(tt) - 1)], tt[np.clip(i, 0, len(tt) - 1)]
    nearest = np.minimum(np.abs(t - before), np.abs(t - after))
    d = np.hypot(tr[:, 1] - ex, tr[:, 2] - ny)
    d[nearest > MAX_TICK_GAP_S] = np.nan
    return t, d


def trajectories_figure(data: RunData) -> Figure:
    """Fig. 6 of the paper: the UAVs' true tracks, the VL and the waypoints in the local frame.

    East/north in metres, equal aspect; the waiting circle about the beacon (radius R0); WP0
    and WP1.. labelled; where each agent entered each phase, a marker and the phase number.
    """
    geo = data.geometry
    fig = Figure(figsize=(9, 7.5), dpi=DPI, layout="constrained")
    ax = fig.add_subplot()
    for k, s in enumerate(data.sysids):
        tr = data.truth.get(s)
        if tr is None or not len(tr):
            continue
        c = _colour(k)
        ax.plot(tr[:, 1], tr[:, 2], color=c, lw=0.9, label=f"UAV {s}", gid=f"track-{s}")
        hist = data.agent_phases.get(s, [])
        if not hist:
            continue
        ts = np.array([t for _, t in hist])
        # The phase changes at a tick; the truth sample nearest it is where the aircraft was.
        j = np.clip(np.searchsorted(tr[:, 0], ts), 0, len(tr) - 1)
        j_prev = np.clip(j - 1, 0, len(tr) - 1)
        j = np.where(np.abs(tr[j_prev, 0] - ts) < np.abs(tr[j, 0] - ts), j_prev, j)
        near = np.abs(tr[j, 0] - ts) <= MAX_TICK_GAP_S
        xs, ys = tr[j[near], 1], tr[j[near], 2]
        ax.plot(xs, ys, ls="none", marker="o", ms=5, mfc="white", mec=c, gid=f"phase-mark-{s}")
        for (p, _), x, y in zip([h for h, m in zip(hist, near, strict=True) if m], xs, ys, strict=True):
            ax.annotate(str(p), (x, y), xytext=(4, 4), textcoords="offset points", fontsize=8, color=c)
    t_vl, vx, vy = vl_track(data)
    if len(t_vl):
        ax.plot(vx, vy, color="k", lw=1.2, ls="--", label="virtual leader", gid="vl")
    if geo.get("beacon") is not None:
        bx, by = geo["beacon"]
        ax.plot([bx], [by], marker="+", ms=10, color="k", ls="none", gid="beacon")
        ax.annotate("$X_c$", (bx, by), xytext=(5, -12), textcoords="offset points", fontsize=9)
        if geo.get("R0"):
            a = np.linspace(0.0, 2.0 * np.pi, 181)
            ax.plot(bx + geo["R0"] * np.cos(a), by + geo["R0"] * np.sin(a), color="0.6", lw=0.8, ls="-.",
                    label=f"waiting circle R0 = {geo['R0']:g} m", gid="waiting-circle")
    if geo.get("wp0") is not None:
        x, y = geo["wp0"]
        ax.plot([x], [y], marker="^", ms=8, color="tab:green", ls="none", gid="wp0")
        ax.annotate("WP0", (x, y), xytext=(6, -4), textcoords="offset points", fontsize=9)
    if geo["waypoints"]:
        W = np.array(geo["waypoints"])
        ax.plot(W[:, 0], W[:, 1], marker="s", ms=7, color="tab:red", ls="none", label="waypoints", gid="waypoint")
        for i, (x, y) in enumerate(W, start=1):
            ax.annotate(f"WP{i}", (x, y), xytext=(6, 4), textcoords="offset points", fontsize=9)
    if not data.truth:
        _empty_note(ax, "truth positions")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title("Trajectories (cf. paper Fig. 6); markers: phase entered")
    ax.grid(True, lw=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    return fig


def distance_figure(data: RunData) -> Figure:
    """Fig. 7 of the paper: per UAV, the real distance to the VL and the desired one against time.

    Real: from the TRUE position (truth.csv) to the VL the agent computed (ticks.csv). Desired:
    the agent's r0. Dotted verticals: the team's phase transitions.
    """
    ids = data.sysids or [0]
    fig = Figure(figsize=(9, 2.3 * len(ids) + 0.8), dpi=DPI, layout="constrained")
    axes = fig.subplots(len(ids), 1, sharex=True, squeeze=False)[:, 0]
    for k, (ax, s) in enumerate(zip(axes, ids, strict=True)):
        t, d = distance_to_vl(data, s)
        tk = data.ticks_of(s)
        ok = np.isfinite(tk["r0"])
        if len(t):
            ax.plot(t, d, color=_colour(k), lw=0.9, label="real", gid=f"real-{s}")
        if ok.any():
            ax.plot(tk["t"][ok], tk["r0"][ok], color="k", lw=0.9, ls="--", label="desired $r_0$", gid=f"desired-{s}")
            # Take-off starts hundreds of metres from the beacon; clip so the tracking error of
            # the circling phases stays readable, as in the paper's figure.
            ax.set_ylim(0.0, 1.6 * float(np.nanmax(tk["r0"][ok])))
        if not len(t) and not ok.any():
            _empty_note(ax, "data")
        _mark_transitions(ax, data.transitions, label_y=1.0)
        _mark_link_faults(ax, data)
        ax.set_ylabel(f"UAV {s}\ndistance (m)")
        ax.grid(True, lw=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title("Distance to the virtual leader (cf. paper Fig. 7)")
    axes[-1].set_xlabel("time (s)")
    return fig


def potential_figure(data: RunData) -> Figure:
    """Fig. 8 of the paper: the (M,N)-potential U against time per agent, and its minimum U*.

    U* is dashed over each phase (over each stretch of it, if the team size changed within the
    phase); dotted verticals: the team's phase transitions. Phase 0 has no coordination and is
    left out.
    """
    fig = Figure(figsize=(9, 4.5), dpi=DPI, layout="constrained")
    ax = fig.add_subplot()
    for k, s in enumerate(data.sysids):
        tk = data.ticks_of(s)
        ok = np.isfinite(tk["potential"]) & (tk["phase"] >= 1)
        if ok.any():
            ax.plot(tk["t"][ok], tk["potential"][ok], color=_colour(k), lw=0.9, label=f"U, UAV {s}",
                    gid=f"potential-{s}")
    tk = data.ticks
    first = True
    if tk and len(tk["t"]):
        for p in np.unique(tk["phase"][np.isfinite(tk["phase"]) & (tk["phase"] >= 1)]):
            sel = (tk["phase"] == p) & np.isfinite(tk["potential_min"])
            if not sel.any():
                continue
            # U* depends on N and M only, so a handful of distinct values per phase at most.
            vals = np.round(tk["potential_min"][sel], 9)
            for v in np.unique(vals):
                ts = tk["t"][sel][vals == v]
                ax.plot([ts.min(), ts.max()], [v, v], color="k", lw=1.2, ls="--", gid=f"ustar-{int(p)}",
                        label="minimum U*" if first else None)
                first = False
    else:
        _empty_note(ax, "ticks")
    _mark_transitions(ax, data.transitions, label_y=1.0)
    _mark_link_faults(ax, data)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("$U^{M,N}$")
    ax.set_title("(M,N)-potential (cf. paper Fig. 8)")
    ax.grid(True, lw=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    return fig
