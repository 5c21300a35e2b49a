"""The one SQP driver of the condensed controllers: step acceptance, watchdog, line search,
QP-failure handling, deadline and iteration limit, and the step's outcome
(:class:`estimation.outcome.StepOutcome`).

:class:`ocp.condensed.CondensedMPC` (one trajectory) and :class:`ocp.multistage.MultiStageMPC`
(a scenario tree, its iterate a list of trajectories) supply only their QP and their
predictions, through the methods of :class:`SQPProblem`; the iteration below is theirs alike
(Nocedal and Wright 2006, ch. 18: SQP with an l1 exact-penalty merit phi):

1. the QP at the iterate (``qp_step``); a failed QP ends the step (``qp_failed``);
2. converged when the QP predicts a merit decrease below ``tol_decrease`` with a step within
   the move tolerances, or a decrease below 1 % of ``tol_decrease`` (a flat merit) - after a
   quasi-Newton QP's convergence is confirmed with the objective's own Hessian
   (``confirm``);
3. the full step, taken on an Armijo decrease phi(V + d) <= phi(V) - armijo * decrease, or
   after a second-order correction (``correction``), or relaxed by the watchdog
   (Nocedal and Wright 2006, algorithm 15.2: taken although the merit rose - a curved active
   limit penalised by rho1 rejects the steps that converge, the Maratos effect - and the
   decrease required within ``watchdog_steps`` full steps, else back to the point it left);
4. else a backtracking line search from half the step to ``min_step``; no decrease along a
   step within the tolerances is convergence (the merit's noise, Newton's tolerance), along a
   longer one ``line_search_failed``;
5. at most ``max_iter`` QPs, and no new iteration after ``time_limit_s`` (None: no deadline)
   - ``iteration_limit``, ``deadline``;
6. with ``rti`` one QP per sample: its step is the move (``real_time_step``); ``converged``
   if that step passes the test of 2., else ``rti_step``.

Whether the step is applied follows :func:`estimation.outcome.decide` and
``accept_unconverged``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from estimation.outcome import StepOutcome, decide
from gtmms_casadi.errors import SolverError

#: The solver's own words per outcome status (MPCStep.status, kept from the IPOPT-like names
#: the controllers reported before).
STATUS_WORDS = {"converged": "Solve_Succeeded", "deadline": "Maximum_CpuTime_Exceeded",
                "iteration_limit": "Maximum_Iterations_Exceeded",
                "line_search_failed": "Search_Direction_Becomes_Too_Small",
                "rti_step": "Real_Time_Iteration"}


@dataclass
class SQPRun:
    """One step's SQP iteration: the data it starts from, the iterate (``V``: block moves,
    or a list of them per scenario; ``pred``: its prediction(s); ``phi``: its merit) and the
    counts reported."""

    x_hat: np.ndarray
    d_hat: float
    ctx: dict
    t0: float                           # perf_counter at the step's start (s)
    V: object
    pred: object
    phi: float
    watchdog: bool
    Hv: object = None                   # quasi-Newton matrix (or one per scenario)
    ref: dict | None = None             # watchdog: the point a relaxed step left
    reason: str = "iteration_limit"     # the outcome status (estimation.outcome.STATUSES)
    status: str = "Maximum_Iterations_Exceeded"   # the solver's words
    it: int = 0
    lin_point: object = None
    trial_steps: list = field(default_factory=list)
    n_pred: int = 1
    n_soc: int = 0
    n_relaxed: int = 0
    n_restarts: int = 0
    n_refreshed: int = 0                # sensitivities refreshed at the solution
    n_linear: int = 0                   # QPs on a linearised prediction before the first

    @property
    def converged(self) -> bool:
        return self.reason == "converged"

    def accept(self, V, pred, phi):
        """Move the iterate to V (its prediction and merit)."""
        self.V, self.pred, self.phi = V, pred, phi

    def end(self, reason: str, status: str | None = None):
        self.reason, self.status = reason, status or STATUS_WORDS[reason]


class SQPProblem:
    """What a controller supplies to :func:`iterate` (a mixin of the controllers): the
    ``options`` (:class:`ocp.condensed.CondensedOptions`) and these methods.  A step object
    ``qs`` (the QP's step) has at least ``decrease`` (the predicted merit decrease) and
    ``small`` (within the move tolerances)."""

    def time_limit(self) -> float | None:
        return self.options.time_limit_s

    def qp_step(self, run: SQPRun):                    # pragma: no cover - interface
        raise NotImplementedError

    def confirm(self, run: SQPRun, qs):
        """A converged step confirmed (default: as it is)."""
        return qs

    def real_time_step(self, run: SQPRun, qs):          # pragma: no cover - interface
        raise NotImplementedError

    def full_trial(self, run: SQPRun, qs):              # pragma: no cover - interface
        """(V_t, prediction, merit) of the full step ((None, inf) merit if Newton failed)."""
        raise NotImplementedError

    def line_trial(self, run: SQPRun, qs, a: float):    # pragma: no cover - interface
        """(V_t, prediction, merit) of the step shortened to a."""
        raise NotImplementedError

    def correction(self, run: SQPRun, qs, Vt, pt):
        """A second-order correction of a rejected full step: (V, prediction, merit) or
        None (default: none)."""
        return None

    def before_accept(self, run: SQPRun, qs, Vt, pt):
        """Called before the iterate moves to Vt (default: nothing)."""


def done(options, decrease: float, small: bool) -> bool:
    """The convergence test on the QP's predicted merit decrease and step (module docstring,
    2.)."""
    return decrease <= options.tol_decrease and (small or decrease <= 1e-2 * options.tol_decrease)


def iterate(problem: SQPProblem, run: SQPRun):
    """SQP iterations from run's iterate until converged or out of iterations or time; a QP
    failure ends them at the last accepted iterate (run.reason says why they ended)."""
    o = problem.options
    limit = problem.time_limit()
    try:
        while run.it < o.max_iter:
            if run.it and limit is not None and time.perf_counter() - run.t0 > limit:
                run.end("deadline")
                break
            run.it += 1
            if not _iteration(problem, run):
                break
    except SolverError as exc:
        run.end("qp_failed", str(exc.status or "QP_failed"))


def _iteration(problem: SQPProblem, run: SQPRun) -> bool:
    """One SQP iteration; False when the iteration ends (run.reason says why)."""
    o = problem.options
    qs = problem.qp_step(run)
    if o.rti:
        problem.real_time_step(run, qs)
        run.end("converged" if done(o, qs.decrease, qs.small) else "rti_step",
                "Real_Time_Iteration")
        return False
    if done(o, qs.decrease, qs.small):
        qs = problem.confirm(run, qs)
    if done(o, qs.decrease, qs.small):
        run.end("converged")
        return False
    Vt, pt, phit = problem.full_trial(run, qs)
    if run.ref is not None:
        if _watchdog_continues(problem, run, qs, Vt, pt, phit):
            return True
        qs = _watchdog_return(run)
    elif _full_step(problem, run, qs, Vt, pt, phit):
        return True
    return _backtrack(problem, run, qs)


def _watchdog_continues(problem, run: SQPRun, qs, Vt, pt, phit) -> bool:
    """After a relaxed step: take the full step to Vt while the merit falls (at most
    watchdog_steps steps) until it is below the watchdog's target; False if not."""
    ref = run.ref
    if not (phit <= ref["target"] or (ref["left"] > 0 and phit < run.phi)):
        return False
    problem.before_accept(run, qs, Vt, pt)
    run.accept(Vt, pt, phit)
    ref["left"] -= 1
    if run.phi <= ref["target"]:
        run.ref = None
    run.trial_steps.append(1.0)
    return True


def _watchdog_return(run: SQPRun):
    """Back to the point the relaxed step left (no more watchdog in the sample): the QP step
    taken there, to backtrack along."""
    ref = run.ref
    run.accept(ref["V"], ref["pred"], ref["phi"])
    run.ref, run.watchdog = None, False
    return ref["qp"]


def _full_step(problem, run: SQPRun, qs, Vt, pt, phit) -> bool:
    """The QP's full step to Vt, taken on an Armijo decrease (or after a second-order
    correction) or relaxed by the watchdog; False if not."""
    o = problem.options
    target = run.phi - o.armijo * max(qs.decrease, 0.0)
    accepted = phit <= target
    if not accepted and o.second_order_correction and pt is not None:
        corr = problem.correction(run, qs, Vt, pt)
        if corr is not None and corr[2] <= target:
            (Vt, pt, phit), accepted = corr, True
    if not accepted and run.watchdog and pt is not None:
        run.ref = {"V": run.V, "pred": run.pred, "phi": run.phi, "qp": qs,
                   "target": target, "left": o.watchdog_steps - 1}
        run.n_relaxed += 1
        accepted = True
    if accepted:
        run.trial_steps.append(1.0)
        problem.before_accept(run, qs, Vt, pt)
        run.accept(Vt, pt, phit)
    return accepted


def _backtrack(problem, run: SQPRun, qs) -> bool:
    """Backtracking line search from half the step to min_step, on the Armijo decrease;
    False (the iteration ends) if no step decreases the merit."""
    o = problem.options
    a, accepted = 0.5, False
    while a >= o.min_step:
        Vt, pt, phit = problem.line_trial(run, qs, a)
        if phit <= run.phi - o.armijo * a * max(qs.decrease, 0.0):
            accepted = True
            break
        a *= 0.5
    run.trial_steps.append(a if accepted else 0.0)
    if not accepted:
        # no decrease along a short step: converged to the merit's noise (Newton's
        # tolerance) if the step is short, else a failure of the iteration
        if qs.small:
            run.end("converged", "Solved_To_Acceptable_Level")
        else:
            run.end("line_search_failed")
        return False
    problem.before_accept(run, qs, Vt, pt)
    run.accept(Vt, pt, phit)
    return True


def outcome(problem: SQPProblem, run: SQPRun, who: str) -> StepOutcome:
    """The step's outcome at the final iterate (a relaxed step left unconfirmed undone)."""
    ref = run.ref
    if ref is not None and ref["phi"] < run.phi:
        run.accept(ref["V"], ref["pred"], ref["phi"])
    solve_s = time.perf_counter() - run.t0
    applied = decide(run.reason, problem.options.accept_unconverged)
    msg = f"{who}: {run.status} after {run.it} SQP iteration(s)"
    return StepOutcome(run.reason, int(run.it), float(solve_s), bool(applied), msg)


__all__ = ["STATUS_WORDS", "SQPProblem", "SQPRun", "done", "iterate", "outcome"]
