"""Trade-offs of the throughput optimum: a warm-started sequence of optima against the P80
target or one component's share (:class:`~ocp.optimisation_result.TradeOff`).

A mixin of :class:`ocp.optimise.ThroughputOptimiser` (split from :mod:`ocp.optimise`, whose
docstring states the problem); units t/h, kW, mm, fraction of critical.
"""

from __future__ import annotations

import numpy as np

from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.quiet import progress_line

from .optimisation_result import OptimisationResult, TradeOff, TradeOffPoint
from .optimisation_spec import InfeasibleSpec, OptimisationSpec, ProductTarget


class TradeOffSweeps:
    """The optimiser's trade-off sweeps (module docstring)."""

    def sweep(self, spec: OptimisationSpec, *, p80_targets=None, share=None,
              product_index: int = 0, start=None, progress: bool = False) -> TradeOff:
        """Warm-started sequence of optima: vs the P80 target, or vs one component's share.

        p80_targets: P80 limits (mm) replacing ``spec.product[product_index]`` (a P80 target of
            the blend is added if the spec has none).
        share: (component, fractions): that component's blend fraction fixed at each value.
        progress: print "sweep point i/n" and each solve's IPOPT iterations on stderr.
        Infeasible points are kept as such (with the reason), never as optima.
        """
        if (p80_targets is None) == (share is None):
            raise InputError("sweep: give either p80_targets or share")
        if p80_targets is not None:
            values = [float(v) for v in p80_targets]
            base = list(spec.product)
            comp = base[product_index].component if product_index < len(base) else None
            specs = []
            for v in values:
                prod = list(base)
                target = ProductTarget.p80(v, comp)
                if product_index < len(prod):
                    prod[product_index] = target
                else:
                    prod.append(target)
                specs.append(spec.with_(product=tuple(prod)))
            variable, unit = f"P80 target ({comp or 'blend'})", "mm"
        else:
            name, fractions = share
            self._component(name, "sweep share")
            values = [float(v) for v in fractions]
            specs = []
            for v in values:
                bb = dict(spec.blend_bounds)
                bb[name] = (v, v)
                specs.append(spec.with_(blend_bounds=bb))
            variable, unit = f"{name} share", "fraction"
        # continuation: from the value nearest the start outward, each solve warm-started
        # from its neighbour (a far jump in the target can cost IPOPT hundreds of iterations)
        order = np.argsort(values)
        centre = self._nearest(values, order, start, p80_targets is not None, share,
                               product_index)
        points = [None] * len(values)
        done = 0
        for branch in (order[centre:], order[:centre][::-1]):
            last = start
            for j in branch:
                done += 1
                if progress:
                    progress_line(f"sweep point {done}/{len(values)}: {variable} = "
                                  f"{values[j]:.4g} {unit}")
                try:
                    res = self.solve(specs[j], start=last, progress=progress)
                    points[j] = TradeOffPoint(values[j], res, "optimal", None)
                    last = res
                except InfeasibleSpec as exc:
                    points[j] = TradeOffPoint(values[j], None, "infeasible", str(exc))
                except InputError as exc:   # e.g. a share the other availability bounds exclude
                    points[j] = TradeOffPoint(values[j], None, "infeasible", str(exc))
                except SolverError as exc:   # kept as a failure, never as an optimum
                    points[j] = TradeOffPoint(values[j], None, "failed", str(exc))
        return TradeOff(variable, unit, spec, points)


    @staticmethod
    def _nearest(values, order, start, is_p80, share, product_index) -> int:
        """Position in ``order`` of the value closest to the start's own."""
        if not isinstance(start, OptimisationResult):
            return 0
        ref = None
        if is_p80:
            prod = [t for t in start.spec.product if t.kind == "p80"]
            ref = prod[min(product_index, len(prod) - 1)].size_mm if prod else None
        else:
            ref = start.blend.get(share[0])
        if ref is None:
            return 0
        sorted_values = np.asarray(values)[order]
        return int(np.argmin(np.abs(sorted_values - ref)))
