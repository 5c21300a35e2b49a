"""When an IPOPT answer is an answer: the one acceptance rule of the package.

IPOPT ends with ``Solve_Succeeded`` when its own tolerances (``tol``, ``constr_viol_tol``,
...) are met, and with ``Solved_To_Acceptable_Level`` when, for ``acceptable_iter``
iterations in a row, it met only the much looser ``acceptable_*`` tolerances (IPOPT's
defaults let the constraint violation be 1e-2 there).  CasADi counts both as
``stats["success"]``.  A point at the acceptable level can be far from a steady state: a
calibration once printed ``energy.fine_tail_exponent = 8.66`` as its answer with a scaled
residual of 2e-6 in the balances.  So the package applies one rule to the steady state
(:class:`~gtmms_casadi.steady_state.SteadyStateSolver`), the throughput optimiser
(:class:`ocp.optimise.ThroughputOptimiser`) and the calibration
(:class:`estimation.calibration.Calibration`):

1. ``Solve_Succeeded``: accepted (``accepted_by = "Solve_Succeeded"``);
2. ``Solved_To_Acceptable_Level``: accepted only if the **max scaled constraint residual**
   is at most :data:`ACCEPTABLE_RESIDUAL_TOL` and, for the square steady-state system, the
   **mass balance** (max over components of |product - feed| / feed, t/h) closes to
   :data:`ACCEPTABLE_MASS_BALANCE_TOL` (``accepted_by = "Solved_To_Acceptable_Level"``);
3. anything else, or an acceptable point that misses a tolerance: :class:`SolverError`
   carrying IPOPT's status and the residual;
4. and whatever the status, a steady state whose charge and slurry pool do not fit in the
   mill (J V_mill + V_pool > V_mill, :func:`check_fits_in_mill`) is no answer: a
   :class:`SolverError` with status ``beyond_mill_volume`` (a mill fed water but no solids
   once "converged" to 321,277 m3 of water in a 165 m3 mill, issue 25).

The Newton path of the steady state (:mod:`gtmms_casadi.steady_newton`, the default of
:meth:`~gtmms_casadi.steady_state.SteadyStateSolver.solve`) has no IPOPT status of its own:
its point is accepted under rule 1 (status ``Solve_Succeeded``, ``accepted_by`` the same)
only when its max scaled residual is at most ``steady_newton.NEWTON_TOL`` (1e-10, ten times
tighter than IPOPT's ``constr_viol_tol``), its mass balance closes to
:data:`ACCEPTABLE_MASS_BALANCE_TOL`, its filling is within the caps IPOPT's NLP imposes,
and rule 4 and the model's domain hold; anything else hands the start to IPOPT, and the
result's ``method`` ("newton from the cold start", "ipopt from the cold start (newton
failed: ...)") and ``report()["solver"]["name"]`` say which path answered.

The scaled residual is each constraint row in the units the NLP sees: a balance row divided
by the scale of its own variable (a hold-up balance in t/h over the hold-up in t, so 1/h: the
fraction of the hold-up per hour that does not balance), a lifted definition by its
aggregate's magnitude, inequality rows by their violation of the bounds.  1e-8 is ten times
the ``constr_viol_tol`` (1e-9) that ``Solve_Succeeded`` requires: an imbalance of 1e-8 of the
hold-up per hour, far below what any survey measures, and far above rounding (Newton-polished
steady states reach 1e-13).  The same tolerance of 1e-8 on the relative mass balance keeps a
reported product within 10 g/h per 1000 t/h of the feed.

Results report both numbers: ``report()["solver"]["max_residual"]`` and
``report()["solver"]["accepted_by"]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import SolverError

#: Largest max scaled constraint residual of an accepted ``Solved_To_Acceptable_Level``.
ACCEPTABLE_RESIDUAL_TOL = 1e-8
#: Largest relative mass-balance error of an accepted acceptable-level steady state.
ACCEPTABLE_MASS_BALANCE_TOL = 1e-8

SUCCEEDED = "Solve_Succeeded"
ACCEPTABLE = "Solved_To_Acceptable_Level"


@dataclass(frozen=True)
class Acceptance:
    """Why a solve was accepted: the status that accepted it and the residuals checked."""

    accepted_by: str
    status: str
    max_residual: float
    mass_balance: float | None = None

    def as_dict(self) -> dict:
        out = {"accepted_by": self.accepted_by, "max_residual": self.max_residual,
               "residual_tolerance": ACCEPTABLE_RESIDUAL_TOL}
        if self.mass_balance is not None:
            out["mass_balance_relative_error"] = self.mass_balance
        return out


def constraint_violation(g, lbg, ubg) -> float:
    """Largest violation of lbg <= g <= ubg (0 when every row holds; inf for NaN rows)."""
    g = np.asarray(g, dtype=float).ravel()
    if g.size == 0:
        return 0.0
    lo = np.broadcast_to(np.asarray(lbg, dtype=float), g.shape)
    hi = np.broadcast_to(np.asarray(ubg, dtype=float), g.shape)
    viol = np.maximum(lo - g, g - hi)
    viol = np.where(np.isnan(viol), np.inf, viol)
    return float(max(np.max(viol), 0.0))


def accept(status: str, max_residual: float, *, mass_balance: float | None = None,
           what: str = "the solve", stats: dict | None = None,
           residual_tol: float = ACCEPTABLE_RESIDUAL_TOL) -> Acceptance:
    """Apply the package's acceptance rule (module docstring); raise :class:`SolverError`.

    status: IPOPT's return status; max_residual: the max scaled constraint residual at the
    point to be returned; mass_balance: its relative mass-balance error (square steady-state
    systems only); what: the job, for the message ("calibration to survey X");
    residual_tol: the residual tolerance of rule 2 (the controllers and estimators, whose
    own ``constr_viol_tol`` is looser, pass theirs: an acceptable point is then held to what
    ``Solve_Succeeded`` requires of them).
    """
    ACCEPTABLE_RESIDUAL_TOL = residual_tol  # noqa: N806 - the rule's tolerance for this call
    r = float(max_residual)
    mb = None if mass_balance is None else float(mass_balance)
    if status == SUCCEEDED:
        return Acceptance(SUCCEEDED, status, r, mb)
    if status == ACCEPTABLE:
        bad = []
        if not (math.isfinite(r) and r <= ACCEPTABLE_RESIDUAL_TOL):
            bad.append(f"max scaled constraint residual {r:.3g} > {ACCEPTABLE_RESIDUAL_TOL:g}")
        if mb is not None and not (math.isfinite(mb) and mb <= ACCEPTABLE_MASS_BALANCE_TOL):
            bad.append(f"mass balance relative error {mb:.3g} > {ACCEPTABLE_MASS_BALANCE_TOL:g}")
        if not bad:
            return Acceptance(ACCEPTABLE, status, r, mb)
        raise SolverError(
            f"{what} stopped at IPOPT's acceptable level, not converged: "
            + " and ".join(bad) + " (the package's acceptance rule, gtmms_casadi.acceptance); "
            "the point is not an answer", status, stats)
    raise SolverError(f"{what} did not converge (max scaled constraint residual {r:.3g})",
                      status, stats)


def is_accepted(status: str, max_residual: float, mass_balance: float | None = None, *,
                residual_tol: float = ACCEPTABLE_RESIDUAL_TOL) -> bool:
    """The rule as a predicate (no exception)."""
    try:
        accept(status, max_residual, mass_balance=mass_balance, residual_tol=residual_tol)
    except SolverError:
        return False
    return True


#: Status of a converged point that does not fit in the mill (rule 4).
BEYOND_MILL_VOLUME = "beyond_mill_volume"


def check_fits_in_mill(charge_m3: float, pool_m3: float, mill_m3: float, *,
                       what: str = "") -> None:
    """Rule 4: raise :class:`SolverError` (status :data:`BEYOND_MILL_VOLUME`) if the charge
    (bulk volume J V_mill, m3, voids included) and the slurry pool beyond its voids (m3)
    hold more than the mill's internal volume (m3), or are not finite.  ``what``: the state,
    for the message ("of mill X at 453 t/h")."""
    total = float(charge_m3) + float(pool_m3)
    if math.isfinite(total) and total <= float(mill_m3) * (1.0 + 1e-9):
        return
    raise SolverError(
        f"no steady state{' ' + what if what else ''}: the converged point holds "
        f"{_m3(total)} in a {_m3(mill_m3)} mill (charge {_m3(charge_m3)}, slurry pool "
        f"{_m3(pool_m3)}), and a state beyond the mill's volume is no answer (the package's "
        f"acceptance rule, gtmms_casadi.acceptance): what enters cannot leave fast enough at "
        f"these inputs - check the feed rate, the water and the transport and grate "
        f"parameters", BEYOND_MILL_VOLUME)


def _m3(v: float) -> str:
    """A volume in m3 as an engineer writes it: whole m3 with thousands grouped from 1000 m3,
    3 significant figures below."""
    v = float(v)
    if not math.isfinite(v):
        return f"{v} m3"
    return f"{v:,.0f} m3" if abs(v) >= 1000 else f"{v:.3g} m3"
