"""The worker side of a sweep: one model per worker, warm-started solves along a chunk.

A task is :func:`run_chunk` over a chunk of scenarios (:mod:`.order`).  What the task
receives is plain data (:class:`SweepContext`: the config dict, the job, the key map;
a few kB): no model is pickled.  The worker builds the model and its solver the first time
it meets a config (and structural values, :mod:`.keys`) and keeps it in a module-level
cache (:data:`_ENGINES`, the last :data:`CACHE_SIZE` built), so each worker process builds
once per structural group, whatever the number of tasks.

Along a chunk each solve starts from the previous scenario's converged point (a warm start:
the same ``guess`` / ``start`` the package's own sweeps use) when that neighbour is close;
if a warm start fails the scenario is solved again from the cold-start guess, and only a
cold failure is a failed row.  Close means within :data:`WARM_RADIUS` in the design's unit
coordinates (root mean square over the keys): the steady state's cold guess (per-segment
linear steady states) is already good - on LKAB 3-7 IPOPT iterations - and a start from a
neighbour 0.2-0.3 away took 12-33 in a trial of this session, where one 0.1 away took 4-7,
so a far neighbour is worse than the cold guess.  The job option ``warm_start`` ("auto", the
default, by that radius; "always"; "never") overrides it; the row says which start solved
it (``start``).  The first scenario of every chunk starts cold, so a row does not depend
on which worker ran which chunk before.

Every scenario gives one row (:func:`output_columns`): status ``ok``, ``infeasible`` (the
optimise job's specification cannot be met: the message names it), ``failed`` (no
converged solve: the message is the solver's, in the mill's terms), ``input_error`` or
``error`` (anything else, with the exception's type), never a missing row.
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, SolverError
from .keys import ScenarioMap

#: Largest RMS distance (design unit coordinates) at which "auto" warm-starts.
WARM_RADIUS = 0.12
#: Models kept per worker process (one per structural group met; LKAB: ~100 MB each): more
#: than the bundled sweeps' groups (lkab_ore_variability has 4), so a worker builds each once.
CACHE_SIZE = 6
#: Row statuses.
STATUSES = ("ok", "infeasible", "failed", "input_error", "error")

_ENGINES: "OrderedDict[str, Engine]" = OrderedDict()


def _register_steady() -> None:
    from .jobs import JobKind, register

    register(JobKind("steady", build=_build_steady, solve=_solve_steady,
                     columns=lambda result: steady_columns(result)))


@dataclass(frozen=True)
class SweepContext:
    """What every task needs, as plain data (sent to the workers; a few kB)."""

    config_raw: dict
    config_source: str
    job: dict
    keymap: ScenarioMap
    components: tuple
    #: a circuit's mills when it has several (per-mill columns), else empty
    mills: tuple = ()

    @property
    def token(self) -> str:
        """Hash of the config and the job: the worker cache's key."""
        text = json.dumps([self.config_raw, self.config_source, self.job], sort_keys=True,
                          default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def about(self) -> dict:
        """What :attr:`token` is made of, readable: the config file, a hash of its contents
        and the job (a CSV's fingerprint file; :func:`.store.read_done` names what differs)."""
        contents = json.dumps(self.config_raw, sort_keys=True, default=str)
        return {"config": self.config_source,
                "config_sha256": hashlib.sha256(contents.encode()).hexdigest()[:16],
                "job": json.loads(json.dumps(self.job, sort_keys=True, default=str))}


# ----------------------------------------------------------------------------- columns

def output_columns(components, job_kind: str, circuit: bool = False,
                   mills: tuple = ()) -> list[tuple[str, str]]:
    """(name, type) of the result columns after the scenario id and the varied values;
    type "float", "int" or "str"; a circuit adds its circulating load, a circuit with several
    mills each mill's power, filling and specific energy (per t of fresh feed) and the
    circuit's power (every mill) and specific energy."""
    cols = [("status", "str"), ("message", "str"), ("solver_status", "str"),
            ("iterations", "int"), ("wall_s", "float"), ("build_s", "float"),
            ("start", "str"), ("worker", "str"),
            ("feed_rate_tph", "float"), ("water_tph", "float"), ("speed_fraction", "float")]
    cols += [(f"blend_{c}", "float") for c in components]
    cols += [("power_kw", "float"), ("specific_energy_kwh_t", "float"), ("filling", "float"),
             ("holdup_t", "float")]
    cols += [(f"holdup_{c}_t", "float") for c in components]
    cols += [(f"p80_{c}_mm", "float") for c in components] + [("p80_blend_mm", "float")]
    cols += [("mass_balance_rel_error", "float")]
    if circuit:
        cols += [("circulating_load", "float")]
    for m in mills:
        cols += [(f"power_{m}_kw", "float"), (f"filling_{m}", "float"),
                 (f"specific_energy_{m}_kwh_t", "float")]
    if mills:
        cols += [("circuit_power_kw", "float"), ("circuit_specific_energy_kwh_t", "float")]
    if job_kind == "optimise":
        cols += [("objective_value", "float"), ("active_constraints", "str")]
    return cols


def steady_columns(ss) -> dict:
    """The output columns of a converged steady state (units in the names)."""
    m, L = ss.model, ss.model.layout
    row = {"feed_rate_tph": ss.feed_rate_tph,
           "water_tph": float(L.inputs.get(ss.u, "water")),
           "speed_fraction": float(L.inputs.get(ss.u, "speed")),
           "power_kw": ss.power_kw,
           "specific_energy_kwh_t": float(ss.outputs["specific_energy_kwh_t"]),
           "filling": ss.filling, "holdup_t": ss.holdup_t(),
           "p80_blend_mm": ss.p80_mm(),
           "mass_balance_rel_error": ss.mass_balance_relative_error()}
    if m.is_circuit:
        row["circulating_load"] = float(ss.outputs["circulating_load"])
    if m.mill_units:
        o = ss.outputs
        for j, name in enumerate(m.mill_names):
            power = float(np.atleast_1d(o["mill_power_kw"])[j])
            row[f"power_{name}_kw"] = power
            row[f"filling_{name}"] = float(np.atleast_1d(o["mill_filling"])[j])
            row[f"specific_energy_{name}_kwh_t"] = power / ss.feed_rate_tph \
                if ss.feed_rate_tph > 0 else float("nan")
        total = float(np.sum(np.atleast_1d(o["mill_power_kw"])))
        row["circuit_power_kw"] = total
        row["circuit_specific_energy_kwh_t"] = total / ss.feed_rate_tph \
            if ss.feed_rate_tph > 0 else float("nan")
    for c, b in zip(m.components, L.inputs.get(ss.u, "blend")):
        row[f"blend_{c}"] = float(b)
        row[f"holdup_{c}_t"] = ss.holdup_t(c)
        row[f"p80_{c}_mm"] = ss.p80_mm(c)
    return row


# ----------------------------------------------------------------------------- engines

class Engine:
    """A built model and its job kind's solver (:mod:`.jobs`: steady state, or the
    optimiser that ``ocp`` registers)."""

    def __init__(self, ctx: SweepContext, structural: dict):
        from ..config import parse_config
        from ..mill import MillModel
        from .jobs import job_kind

        t0 = time.perf_counter()
        cfg = parse_config(ctx.config_raw, ctx.config_source)
        if structural:
            cfg = cfg.with_values(structural)
        self.kind = ctx.job["kind"]
        self.job = ctx.job
        self.model = MillModel(cfg)
        self._kind = job_kind(self.kind)
        self.solver = self._kind.build(self.model)
        self.build_s = time.perf_counter() - t0

    def solve(self, params: dict, inputs: dict, start=None, cold_diagnose: bool = True):
        """(result, "warm" | "cold"): from ``start`` if given, again cold if that fails."""
        p = self.model.parameter_values(params)
        if start is not None:
            try:
                return self._solve(p, inputs, start, diagnose=False), "warm"
            except SolverError:
                pass   # a warm start that fails is retried from the cold-start guess
        return self._solve(p, inputs, None, diagnose=cold_diagnose), "cold"

    def _solve(self, p, inputs, start, diagnose):
        return self._kind.solve(self.solver, self.model, self.job, p, inputs, start, diagnose)

    def columns(self, result) -> dict:
        return self._kind.columns(result)


def _build_steady(model):
    from ..steady_state import SteadyStateSolver

    return SteadyStateSolver(model)


def _solve_steady(solver, model, job, p, inputs, start, diagnose):
    return solver.solve(model.inputs(**inputs), p, guess=start, diagnose=diagnose)


def optimisation_spec(job: dict, model, inputs: dict | None = None):
    """The optimise job's specification (its provider's, :mod:`ocp.sweep_job`), with a
    scenario's fixed blend shares and speed as degenerate bounds (InputError for a bad
    option); kept here for the callers of this module."""
    from .jobs import job_kind

    return job_kind("optimise").spec(job, model, inputs)


def _engine(ctx: SweepContext, structural: dict) -> tuple[Engine, bool]:
    """The worker's engine for this config and structural values: (engine, built now)."""
    key = ctx.token + json.dumps(structural, sort_keys=True)
    engine = _ENGINES.get(key)
    if engine is not None:
        _ENGINES.move_to_end(key)
        return engine, False
    engine = Engine(ctx, structural)
    _ENGINES[key] = engine
    while len(_ENGINES) > CACHE_SIZE:
        _ENGINES.popitem(last=False)
    return engine, True


def clear_cache() -> None:
    """Forget the worker's models (tests and benchmarks)."""
    _ENGINES.clear()


# ----------------------------------------------------------------------------- tasks

def run_chunk(ctx: SweepContext, ids, rows, coords=None) -> list[dict]:
    """One task: the scenarios ``ids`` with values ``rows`` (varied order), in order, each
    warm-started from the one before when it is close (``coords``: the design's unit
    coordinates; module docstring); one result dict per scenario."""
    worker = f"{socket.gethostname()}:{os.getpid()}"
    diagnose = bool(ctx.job.get("diagnose", True))
    policy = ctx.job.get("warm_start", "auto")
    coords = [None] * len(ids) if coords is None else coords
    out, prev, prev_engine, prev_at = [], None, None, None
    for sid, row, at in zip(ids, rows, coords):
        t0 = time.perf_counter()
        record = {"scenario": int(sid), "worker": worker, "build_s": 0.0,
                  **{v.name: float(x) for v, x in zip(ctx.keymap.varied, row)}}
        try:
            params, inputs, structural = ctx.keymap.split(ctx.keymap.overrides(row))
            engine, built = _engine(ctx, structural)
            if built:
                record["build_s"] = engine.build_s
            warm = prev if engine is prev_engine and _close(policy, prev_at, at) else None
            result, start = engine.solve(params, inputs, warm, cold_diagnose=diagnose)
            record.update(engine.columns(result), status="ok", message="", start=start,
                          solver_status=result.status, iterations=int(result.iterations))
            prev, prev_engine, prev_at = result, engine, at
        except KeyboardInterrupt:
            raise
        except Exception as exc:   # noqa: BLE001 - every failure is a row, never a lost one
            record.update(_failure(exc))
        record["wall_s"] = time.perf_counter() - t0
        out.append(record)
    return out


def _close(policy: str, a, b) -> bool:
    """Whether to warm-start at design point b from the solution at a."""
    if policy == "never":
        return False
    if policy == "always":
        return True
    if a is None or b is None:   # "auto" without coordinates: no distance, no warm start
        return False
    d = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    return bool(np.sqrt(np.mean(d * d)) <= WARM_RADIUS)


def _failure(exc: Exception) -> dict:
    from .jobs import failure_status

    if failure_status(exc) == "infeasible":
        status = "infeasible"
    elif isinstance(exc, SolverError):
        status = "failed"
    elif isinstance(exc, InputError):
        status = "input_error"
    else:
        status = "error"
    message = str(exc) if status != "error" else f"{type(exc).__name__}: {exc}"
    return {"status": status, "message": message, "start": "cold",
            "solver_status": getattr(exc, "status", "") or ""}


def warm_up(ctx: SweepContext, structural: dict | None = None) -> float:
    """Build this worker's engine ahead of the tasks (benchmarks); its build time, s."""
    engine, built = _engine(ctx, structural or {})
    return engine.build_s if built else 0.0


def unit_rows(values: np.ndarray) -> list[list[float]]:
    """Scenario values as plain lists (what a task carries)."""
    return [list(map(float, r)) for r in np.asarray(values, dtype=float)]


_register_steady()
