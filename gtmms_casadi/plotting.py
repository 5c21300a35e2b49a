"""Plots where comminution engineers look: % passing vs size on a log axis, trends vs time.

Plotting reads results (steady states, simulations); it never computes physics.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

COLOURS = ["tab:blue", "tab:red", "tab:green", "tab:purple", "tab:brown"]


#: Labelled sizes of a log size axis (mm): the 1-3-10 series sieve charts use.
SIZE_TICKS_MM = (0.01, 0.03, 0.1, 0.3, 1, 3, 10, 30, 100, 300, 1000)


def log_size_ticks(ax, low: float, high: float):
    """Plain labels (0.1, 0.3, 1, 3 mm) on a log x axis, no powers of ten."""
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullFormatter

    ticks = [t for t in SIZE_TICKS_MM if low <= t <= high]
    ax.xaxis.set_major_locator(FixedLocator(ticks))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.xaxis.set_minor_formatter(NullFormatter())


def _plain_log_ticks(axis):
    """Plain numbers (0.04, 0.05, 0.3) on a log axis, major and minor, no powers of ten."""
    from matplotlib.ticker import FuncFormatter, LogLocator

    axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 3.0, 5.0)))
    axis.set_minor_locator(LogLocator(base=10, subs=(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0)))
    axis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    axis.set_minor_formatter(FuncFormatter(lambda v, _pos: ""))


def size_axis(ax, sizes):
    """Log size axis over the sieves, 0-100 % passing: the field's way to show a size distribution."""
    ax.set_xscale("log")
    low, high = sizes[-1] * 0.8, sizes[0] * 1.2
    ax.set_xlim(low, high)
    log_size_ticks(ax, low, high)
    ax.set_ylim(0, 100)
    ax.set_xlabel("Size [mm]")
    ax.set_ylabel("Cumulative passing [%]")
    ax.grid(True, which="both", alpha=0.3)


def plot_steady_state(ss, path, feed: bool = True):
    """Product per component and blend (left) and mill contents by segment (right, Fig 9)."""
    fig = steady_state_figure(ss, feed)
    try:
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)
    return path


def steady_state_figure(ss, feed: bool = True):
    """The figure of :func:`plot_steady_state`, not yet saved."""
    m = ss.model
    sizes = m.sizes.sieves
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    ax = axes[0]
    for i, c in enumerate(m.components):
        col = COLOURS[i % len(COLOURS)]
        ax.plot(sizes, ss.passing_percent(c), "-", color=col, label=f"product {c} (P80 {ss.p80_mm(c):.3g} mm)")
    if feed:
        for label, colour, passing in _feed_lines(ss):
            ax.plot(sizes, passing, ":", color=colour, lw=1.5, label=label)
    if len(m.components) > 1:
        ax.plot(sizes, ss.passing_percent(), "k-", lw=2, label=f"product blend (P80 {ss.p80_mm():.3g} mm)")
    ax.axhline(80, color="grey", lw=0.8, ls="--")
    size_axis(ax, sizes)
    ax.set_title(f"Product at {ss.feed_rate_tph:.0f} t/h, {ss.power_kw:.0f} kW, J = {ss.filling:.3f}")
    ax.legend(fontsize=8, loc="upper left")
    ax = axes[1]
    K = m.layout.K
    cmap = plt.get_cmap("viridis")
    for k in range(K):
        ax.plot(sizes, ss.contents_passing_percent(k), color=cmap(k / max(K - 1, 1)),
                label=f"segment {k + 1} ({ss.holdup_t(segment=k):.1f} t)")
    ax.plot(sizes, ss.passing_percent(), "k--", lw=1.5, label="product (blend)")
    size_axis(ax, sizes)
    ax.set_title("Mill contents by segment (feed end 1 to discharge end)")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return fig


def _feed_lines(ss) -> list[tuple[str, str, object]]:
    """(label, colour, % passing) of the feed lines: one per distinct size distribution.

    Components fed from the same feed table have the same distribution; drawn one per
    component the lines lie on top of each other under two labels.  Identical ones (to
    1e-9 % passing) share one line: "feed" when every fed component has it, otherwise
    "feed A, B"."""
    import numpy as np

    m = ss.model
    groups: list[tuple[list[int], object]] = []
    for i, c in enumerate(m.components):
        f = ss.feed_tph(c)
        if not f.sum() > 0:
            continue
        passing = 100 * m.sizes.passing_from_retained(f)
        for members, p in groups:
            if np.allclose(p, passing, rtol=0.0, atol=1e-9):
                members.append(i)
                break
        else:
            groups.append(([i], passing))
    if len(groups) == 1 and len(groups[0][0]) > 1:
        return [("feed", "k", groups[0][1])]
    return [(f"feed {', '.join(m.components[i] for i in members)}",
             COLOURS[members[0] % len(COLOURS)], p) for members, p in groups]


def plot_trends(sim, path):
    """Trends of a simulation with their limits drawn, in a 3 x 2 figure: hold-up, net power
    (installed power drawn), filling (the config's ``[limits] max_filling`` drawn), flows,
    product P80 (``[limits] p80_max_mm`` and the finest sieve drawn) and solids fed to each
    mill.  In a circuit with several mills every mill has its own line in the per-mill panels
    (hold-up, power, filling, feed), in one colour per mill; for one mill the sixth panel is
    its specific energy."""
    fig = trends_figure(sim)
    try:
        fig.savefig(path, dpi=120)
    finally:
        plt.close(fig)
    return path


def trends_figure(sim):
    """The figure of :func:`plot_trends`, not yet saved."""
    fig, axes = plt.subplots(3, 2, figsize=(12, 10), sharex=True)
    mills = _mill_trends(sim)
    _holdup_panel(axes[0, 0], sim, mills)
    _power_panel(axes[0, 1], sim, mills)
    _filling_panel(axes[1, 0], sim, mills)
    _flow_panel(axes[1, 1], sim)
    _p80_panel(axes[2, 0], sim)
    _mill_feed_panel(axes[2, 1], sim, mills)
    for a in axes.ravel():
        a.grid(True, alpha=0.3)
    for a in axes[2]:
        a.set_xlabel("Time [h]")
    fig.suptitle(sim.model.config.name, fontsize=10)
    fig.tight_layout()
    return fig


#: One colour per mill in the per-mill panels (the components keep COLOURS).
MILL_COLOURS = ["k", "tab:purple", "tab:olive", "tab:cyan", "tab:pink", "tab:gray"]


def _mill_trends(sim) -> list[dict]:
    """Per mill (the configuration's own first): name, colour, installed power (kW) and its
    trends (power_kw, filling, holdup_t, feed_tph), read from the simulation's outputs."""
    m = sim.model
    trends = sim.circuit_trends().get("mills", {}) if m.is_circuit else {}
    if not trends:
        return [{"name": m.mill_names[0] if m.is_circuit else "mill", "colour": "k",
                 "installed_kw": m.config.mill.installed_power_kw, "power_kw": sim.power_kw,
                 "filling": sim.filling, "holdup_t": sim.holdup_t(), "feed_tph": None}]
    installed = [m.config.mill.installed_power_kw,
                 *(getattr(u, "installed_power_kw", None) for u in m.mill_units)]
    return [dict(tr, name=name, colour=MILL_COLOURS[k % len(MILL_COLOURS)],
                 installed_kw=installed[k] if k < len(installed) else None)
            for k, (name, tr) in enumerate(trends.items())]


def _mill_label(mills, mill, what: str = "") -> str:
    return f"{mill['name']}{what}" if len(mills) > 1 else (what.strip(" ()") or "mill")


def _holdup_panel(ax, sim, mills):
    m, t = sim.model, sim.t_h
    for mill in mills:
        ax.plot(t, mill["holdup_t"], "-", color=mill["colour"], lw=2,
                label=_mill_label(mills, mill, " (total)"))
    own = mills[0]["name"]
    for i, c in enumerate(m.components):
        ax.plot(t, sim.holdup_t(c), color=COLOURS[i % len(COLOURS)], lw=1,
                label=f"{own}: {c}" if len(mills) > 1 else c)
    ax.set_ylabel("Mill hold-up [t]")
    ax.legend(fontsize=8)


def _power_panel(ax, sim, mills):
    t = sim.t_h
    for mill in mills:
        ax.plot(t, mill["power_kw"], "-", color=mill["colour"],
                label=_mill_label(mills, mill, " net power"))
        if mill["installed_kw"]:
            ax.axhline(mill["installed_kw"], color=mill["colour"], ls="--", lw=1,
                       label=_mill_label(mills, mill, " installed"))
    ax.set_ylabel("Net power [kW]")
    ax.legend(fontsize=8)


def _filling_panel(ax, sim, mills):
    t = sim.t_h
    for mill in mills:
        ax.plot(t, mill["filling"], "-", color=mill["colour"],
                label=_mill_label(mills, mill, " filling"))
    limit = sim.model.config.limits.get("max_filling")
    if limit is not None:
        ax.axhline(limit, color="r", ls="--", lw=1,
                   label=f"limit {limit:g}" + (f" ({mills[0]['name']})" if len(mills) > 1 else ""))
    ax.set_ylabel("Charge filling J [-]")
    ax.legend(fontsize=8)


def _flow_panel(ax, sim):
    m, t = sim.model, sim.t_h
    ax.step(t, sim.feed_rate_tph, "k-", where="post", label="fresh feed")
    ax.plot(t, sim.product_tph(), "b-", label="product")
    if m.is_circuit:
        # the recycles, read from the simulation's own stream outputs
        report = sim.circuit_trends()
        for k, name in enumerate(m.flowsheet.circulating):
            ax.plot(t, report["stream_solids_tph"][name], "--", color=COLOURS[(k + 2) % 5],
                    label=f"recycle: {name}")
    ax.set_ylabel("Flow [t/h]")
    ax.legend(fontsize=8)


def _p80_panel(ax, sim):
    """Product P80 on a log axis; a P80 at the finest sieve means "at or below it" (the grid
    does not resolve finer), so the band below the finest sieve is shaded, not a value."""
    m, t = sim.model, sim.t_h
    for i, c in enumerate(m.components):
        ax.plot(t, sim.p80_mm(c), color=COLOURS[i % len(COLOURS)], label=c)
    if len(m.components) > 1:
        ax.plot(t, sim.p80_mm(), "k-", lw=2, label="blend")
    finest = float(m.sizes.sieves[-1])
    limit = m.config.limits.get("p80_max_mm")
    if limit is not None:
        ax.axhline(limit, color="r", ls="--", lw=1, label=f"limit {limit:g} mm")
    ax.set_yscale("log")
    low = min(ax.get_ylim()[0], finest * 0.9)
    ax.axhspan(low, finest, color="grey", alpha=0.15, lw=0,
               label=f"at or below the finest sieve ({finest:.3g} mm)")
    ax.set_ylim(bottom=low)
    _plain_log_ticks(ax.yaxis)
    ax.set_ylabel("Product P80 [mm]")
    ax.legend(fontsize=8)


def _mill_feed_panel(ax, sim, mills):
    """Solids fed to each mill (fresh feed plus recycles) in a circuit; for one mill, whose
    feed is the fresh feed of the flow panel, its specific energy (kWh/t, model output)."""
    t = sim.t_h
    if mills[0]["feed_tph"] is None:
        ax.plot(t, sim.outputs["specific_energy_kwh_t"], "k-", label="net specific energy")
        ax.set_ylabel("Specific energy [kWh/t]")
    else:
        for mill in mills:
            ax.plot(t, mill["feed_tph"], "-", color=mill["colour"],
                    label=_mill_label(mills, mill, " fed"))
        ax.set_ylabel("Solids fed to the mill [t/h]")
    ax.legend(fontsize=8)
