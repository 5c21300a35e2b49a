"""The sweep's ``optimise`` job kind (``gtmms sweep`` with ``[job] kind = "optimise"``).

The sweep runner (:mod:`gtmms_casadi.sweep.runner`) is a layer below the optimiser, so it
does not import it: this module registers the job kind with :func:`gtmms_casadi.sweep.jobs.
register` when it is imported, and the sweep imports it by name on first use
(:data:`gtmms_casadi.sweep.jobs.PROVIDERS`).  Each scenario is one
:class:`ocp.optimise.ThroughputOptimiser` solve from the job's options, the scenario's blend
shares and speed fixed as degenerate bounds, its water as a water-to-solids ratio.
"""

from __future__ import annotations

from gtmms_casadi.errors import InputError
from gtmms_casadi.sweep.jobs import JobKind, register
from gtmms_casadi.sweep.runner import steady_columns

from .optimise import (DEFAULT_FILLING_MAX, InfeasibleSpec, OptimisationSpec, ProductTarget,
                       ThroughputOptimiser)


def optimisation_spec(job: dict, model, inputs: dict | None = None) -> OptimisationSpec:
    """The ``OptimisationSpec`` of an optimise job, with a scenario's fixed blend shares
    and speeds (the first mill's, the other mills') as degenerate bounds
    (:class:`InputError` for a bad option)."""
    inputs = inputs or {}
    product = ()
    if job.get("p80_max_mm") is not None:
        of = job.get("p80_of", "blend")
        if of != "blend" and of not in model.components:
            raise InputError(f"job.p80_of: unknown component {of!r}; the model has "
                             f"{model.components} (or 'blend')")
        product = (ProductTarget.p80(float(job["p80_max_mm"]), None if of == "blend" else of),)
    raw = job.get("blend_bounds", {})
    if not isinstance(raw, dict) or not all(isinstance(v, list) for v in raw.values()):
        raise InputError(f"job.blend_bounds: must be a table {{component = [lo, hi]}}, "
                         f"got {raw!r}")
    bounds = {k: tuple(v) for k, v in raw.items()}
    for c in bounds:
        if c not in model.components:
            raise InputError(f"job.blend_bounds: unknown component {c!r}; the model has "
                             f"{model.components}")
    for c, share in inputs.get("blend", {}).items():
        bounds[c] = (share, share)
    speed = job.get("speed_bounds")
    if "speed" in inputs:
        speed = (inputs["speed"], inputs["speed"])
    return OptimisationSpec(
        objective=job.get("objective", "throughput"), product=product,
        power_max_kw=job.get("power_max_kw"), filling_max=job.get("filling_max", DEFAULT_FILLING_MAX),
        blend_bounds=bounds,
        feed_bounds_tph=_maybe_pair(job.get("feed_bounds_tph")),
        speed_bounds=_maybe_pair(speed),
        mill_speed_bounds={m: (v, v) for m, v in inputs.get("unit_speeds", {}).items()})


def _maybe_pair(value):
    return None if value is None else tuple(value)


def _build(model):
    opt = ThroughputOptimiser(model)
    opt.sweep_water_ratio = opt.water_ratio   # the config's, restored for every scenario
    return opt


def _solve(opt, model, job, p, inputs, start, diagnose):
    opt.p = p   # the optimiser reads its parameters from this attribute
    water = inputs.get("water")
    opt.water_ratio = opt.sweep_water_ratio if water is None else \
        water / model.config.feed["rate_tph"]
    return opt.solve(optimisation_spec(job, model, inputs), start=start)


def _columns(result) -> dict:
    row = steady_columns(result.steady_state)
    row["objective_value"] = float(result.objective_value)
    row["active_constraints"] = "; ".join(c.name for c in result.active)
    return row


register(JobKind("optimise", build=_build, solve=_solve, columns=_columns,
                 check=lambda job, model: optimisation_spec(job, model),
                 failure_status=lambda exc: "infeasible" if isinstance(exc, InfeasibleSpec)
                 else None,
                 spec=optimisation_spec))
