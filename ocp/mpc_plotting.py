"""Plots of the closed-loop MPC study: trends of every controller on one figure."""

from __future__ import annotations

import numpy as np


def plot_closed_loop(study: dict, path: str, title: str | None = None):
    """Feed rate, filling, power, product P80, ore share and the disturbance estimate over
    time, per controller, with the limits dashed and a tracking objective's set-point
    dotted; with speed or water manipulated, a row more for them; on a circuit with several
    mills (``study["mill_limits"]``), a row more with each mill's filling and power and
    their limits; saved to ``path``.  On the
    feed trend, the MPC steps that were held (red crosses) and those applied unconverged
    (open circles) are marked at the move they gave (``study["steps"]``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = study["scenario"]
    trends = study["trends"]
    moved = [k for k in ("speed", "water") if k in (sc.get("manipulated") or [])]
    mills = study.get("mill_limits") or {}
    rows = 3 + bool(moved) + bool(mills)
    fig, axes = plt.subplots(rows, 2, figsize=(11, 3 * rows), sharex=True)
    ax = axes.ravel()
    colours = {"MPC+EKF": "tab:blue", "MPC+MHE": "tab:purple", "PI": "tab:orange",
               "PI meeting limits": "tab:green"}
    for name, tr in trends.items():
        c = colours.get(name)
        t = np.asarray(tr["t_h"])
        ax[0].step(t, tr["feed_tph"], where="post", color=c, label=name)
        _mark_steps(ax[0], (study.get("steps") or {}).get(name) or [], t, tr["feed_tph"], name)
        ax[1].plot(t, tr["filling"], color=c, label=name)
        ax[2].plot(t, tr["power_kw"], color=c, label=name)
        ax[3].plot(t, tr["p80_mm"], color=c, label=f"{name} (true)")
        ax[3].plot(t, tr["p80_meas_mm"], ".", color=c, ms=2, alpha=0.4)
        ax[4].plot(t, np.asarray(tr["share"]) * 100, color=c, label=f"{name} fed")
        if np.any(np.isfinite(tr["share_hat"])):
            ax[4].plot(t, np.asarray(tr["share_hat"]) * 100, ":", color=c, lw=0.8,
                       label=f"{name} estimate")
        used = np.asarray(tr.get("share_used", []), dtype=float)
        if used.size and np.any(np.isfinite(used)):
            ax[4].plot(t, used * 100, "--", color=c, label=f"{name} estimate, filtered")
        ax[5].plot(t, tr["weight_t"], color=c, label=f"{name} (true)")
        ax[5].plot(t, tr["weight_meas_t"], ".", color=c, ms=2, alpha=0.4)
        if moved and "speed" in tr:
            ax[6].step(t, np.asarray(tr["speed"]) * 100, where="post", color=c, label=name)
            ax[7].step(t, tr["water"], where="post", color=c, label=name)
    lim = dict(color="k", ls="--", lw=1)
    panel = {"power": 2, "holdup": 5, "load": 5, "p80": 3}.get(sc.get("objective"))
    if panel is not None and sc.get("setpoint") is not None:
        ax[panel].axhline(sc["setpoint"], color="k", ls=":", lw=1.2, label="set-point")
    if moved:
        for a, key, scale in ((ax[6], "speed", 100), (ax[7], "water", 1)):
            if sc.get(f"{key}_min") is not None:
                a.axhline(sc[f"{key}_min"] * scale, **lim, label="bounds")
                a.axhline(sc[f"{key}_max"] * scale, **lim)
    ax[1].axhline(sc["max_filling"], **lim, label="limit")
    p_max = study.get("max_power_kw")
    if p_max:
        ax[2].axhline(p_max, **lim, label="installed")
    ax[3].axhline(sc["p80_max_mm"], **lim, label="spec")
    any_lower = [tr for tr in trends.values() if np.any(np.isfinite(tr["share_lower"]))]
    if any_lower:
        tr = any_lower[0]
        ax[4].plot(tr["t_h"], np.asarray(tr["share_lower"]) * 100, **lim,
                   label="minimum (soft ore available)")
    labels = ["fresh feed (t/h)", "charge filling J (-)", "net power (kW)",
              "product P80 (mm)", "hard-ore share of the feed (%)", "mill weight, solids (t)",
              "mill speed (% of critical)", "feed water (t per t ore)"]
    labels = labels[:6] + (labels[6:] if moved else [])
    if mills:
        own = next(iter(mills))
        labels[1:3] = [f"charge filling J, {own} (-)", f"net power, {own} (kW)"]
        _plot_mills(ax[-2], ax[-1], trends, mills, colours)
        labels += ["charge filling per mill (-)", "net power per mill (kW)"]
    for a, lab in zip(ax, labels):
        a.set_ylabel(lab)
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    for a in axes[-1]:
        a.set_xlabel("time (h)")
    fig.suptitle(title or f"closed loop: {sc['name']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_mills(ax_fill, ax_power, trends: dict, mills: dict, colours: dict):
    """Each mill's filling and net power (a line style per mill, a colour per controller)
    with its limits dashed (``study["mill_limits"]``: the ones the MPC holds, and those it
    only monitors, marked so in the legend)."""
    styles = ["-", "--", "-.", ":"]
    for i, (mill, lim) in enumerate(mills.items()):
        ls = styles[i % len(styles)]
        for name, tr in trends.items():
            t = np.asarray(tr["t_h"])
            c = colours.get(name)
            if f"filling_{mill}" in tr:
                ax_fill.plot(t, tr[f"filling_{mill}"], ls, color=c, label=f"{mill}, {name}")
                ax_power.plot(t, tr[f"power_{mill}_kw"], ls, color=c, label=f"{mill}, {name}")
        how = "" if lim.get("held_by_mpc") else " (monitored)"
        grey = str(0.15 + 0.25 * (i % 3))
        if lim.get("max_filling") is not None:
            ax_fill.axhline(lim["max_filling"], color=grey, ls="--", lw=1,
                            label=f"{mill} limit{how}")
        ax_power.axhline(lim["max_power_kw"], color=grey, ls="--", lw=1,
                         label=f"{mill} limit{how}")


def _mark_steps(ax, steps: list, t, feed, name: str):
    """Markers on the feed trend at the samples whose step was held or applied unconverged
    (the feed in force after the step)."""
    t = np.asarray(t, dtype=float)
    feed = np.asarray(feed, dtype=float)
    held, unconv = [], []
    for rec in steps:
        k = int(np.argmin(np.abs(t - rec["t_h"])))
        point = (t[k], feed[min(k + 1, feed.size - 1)])
        if rec.get("held"):
            held.append(point)
        elif rec.get("status") != "converged":
            unconv.append(point)
    if held:
        ax.plot(*zip(*held), "x", color="tab:red", ms=7, mew=1.8,
                label=f"{name}: move held ({len(held)})")
    if unconv:
        ax.plot(*zip(*unconv), "o", mfc="none", color="tab:red", ms=6,
                label=f"{name}: unconverged, applied ({len(unconv)})")
