"""``gtmms sweep --plot``: the distribution of the answer and what drives it.

One figure, four panels: the distribution of the headline output (the optimise job's
throughput, or the steady job's specific energy; histogram), the product P80 of each
component and the blend (empirical CDFs on a log size axis with plain mm labels), and a
tornado chart for each of the two (the swing of the output between the low and the high
fifth of each key, bars sorted by first-order index where there is one, labelled with S1
and ST; :mod:`.analysis`).  Matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..plotting import COLOURS, SIZE_TICKS_MM, log_size_ticks  # noqa: E402
from . import analysis  # noqa: E402

#: Finer labelled sizes (mm) for a P80 axis that spans less than one 1-3-10 step.
FINE_TICKS_MM = tuple(m * 10.0 ** e for e in range(-2, 4) for m in (1, 1.5, 2, 3, 5, 7))


def plot_sweep(cols: dict, spec, unit: np.ndarray, components, path: str) -> None:
    """Write the sweep figure (module docstring) to ``path``."""
    ok = cols["status"].astype(str) == "ok"
    main, p80 = analysis.headline_outputs(spec.job["kind"], cols)[:2]
    fig, axes = plt.subplots(2, 2, figsize=(12, 8.5))
    _histogram(axes[0, 0], cols[main][ok], main, ok)
    _p80_ecdf(axes[0, 1], cols, ok, components)
    for ax, out in ((axes[1, 0], main), (axes[1, 1], p80)):
        sens, method = analysis.sensitivities(cols, spec, unit, out)
        _tornado(ax, sens, out, method)
    n, bad = len(ok), int((~ok).sum())
    fig.suptitle(f"{spec.name}: {n} scenarios, {n - bad} solved" +
                 (f", {bad} without an answer" if bad else ""), fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _histogram(ax, values, column, ok) -> None:
    label, unit = analysis.label(column)
    v = values[np.isfinite(values)]
    if v.size:
        ax.hist(v, bins=min(40, max(8, v.size // 15)), color=COLOURS[0], alpha=0.8)
        for p, q in analysis.percentiles(v).items():
            ax.axvline(q, color="k", lw=0.8, ls="--")
            ax.annotate(f"P{p}\n{q:.4g}", (q, 1), xycoords=("data", "axes fraction"),
                        ha="center", va="top", fontsize=8)
    ax.set_xlabel(f"{label} [{unit}]")
    ax.set_ylabel("scenarios")
    ax.set_title(f"distribution of the {label}", fontsize=10)
    ax.grid(True, alpha=0.3)


def _p80_ecdf(ax, cols, ok, components) -> None:
    names = list(components) + (["blend"] if len(components) > 1 else [])
    lo, hi = np.inf, 0.0
    for i, c in enumerate(names):
        v = np.sort(cols[f"p80_{c}_mm"][ok])
        v = v[np.isfinite(v) & (v > 0)]
        if v.size == 0:
            continue
        lo, hi = min(lo, v[0]), max(hi, v[-1])
        colour = "k" if c == "blend" else COLOURS[i % len(COLOURS)]
        ax.step(v, np.arange(1, v.size + 1) / v.size * 100.0, where="post", color=colour,
                lw=2 if c == "blend" else 1.2, label=f"{c} (median {np.median(v):.3g} mm)")
    ax.set_xscale("log")
    if hi > 0:
        low, high = lo / 1.3, hi * 1.3
        ax.set_xlim(low, high)
        _size_ticks(ax, low, high)
    ax.set_xlabel("product P80 [mm]")
    ax.set_ylabel("scenarios at or below [%]")
    ax.set_ylim(0, 100)
    ax.set_title("product P80 over the scenarios (empirical CDF)", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")


def _size_ticks(ax, low: float, high: float) -> None:
    """Plain mm labels on the log P80 axis (the 1-3-10 series, finer over a short span)."""
    from matplotlib.ticker import FixedLocator

    log_size_ticks(ax, low, high)
    if sum(low <= t <= high for t in SIZE_TICKS_MM) < 2:
        ax.xaxis.set_major_locator(FixedLocator([t for t in FINE_TICKS_MM
                                                 if low <= t <= high]))


def _tornado(ax, sens, column, method) -> None:
    """One bar per key from the mean output at its low fifth to that at its high fifth
    (relative to the overall mean); red where the output rises with the key."""
    label, unit = analysis.label(column)
    order = sorted(sens, key=analysis._magnitude)
    y = np.arange(len(order))
    low = np.array([s.swing_low for s in order])
    high = np.array([s.swing_high for s in order])
    rises = high >= low
    for mask, colour, text in ((rises, COLOURS[1], "rises with the key"),
                               (~rises, COLOURS[0], "falls with the key")):
        if mask.any():
            ax.barh(y[mask], np.abs(high - low)[mask], left=np.minimum(low, high)[mask],
                    color=colour, alpha=0.8, label=text)
    ax.plot(low, y, "k|", ms=12, label="key in its low fifth")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_yticks(y)
    ax.set_yticklabels([_tick(s) for s in order], fontsize=8)
    ax.set_xlabel(f"change of the mean {label} [{unit}]")
    ax.set_title(f"{label}: {method}", fontsize=9)
    ax.grid(True, axis="x", alpha=0.3)
    ax.legend(fontsize=8, loc="best")


def _tick(s) -> str:
    if np.isnan(s.s1):
        return s.name
    text = f"{s.name}\nS1 {s.s1:.2f}"
    return text + (f", ST {s.st:.2f}" if np.isfinite(s.st) else "")
