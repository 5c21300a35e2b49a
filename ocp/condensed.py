"""Condensed (single-shooting) NMPC of the mill: the moves are the only decisions, the model
is simulated, and a small QP is solved per SQP iteration.

Why.  :class:`ocp.mpc.FeedRateMPC` transcribes the horizon by direct collocation (states
and lifted aggregates of every step are NLP variables, ~4000 on the LKAB model) and hands
it to IPOPT with an exact Hessian; 73 % of its ~5 s per step went into factorising the KKT
matrix, which the filling and power limits (sums over every hold-up) make dense.  Here the
states are eliminated: the decision vector is the N feed moves (and N shares with blend
control), optionally blocked, plus the slacks of the soft output constraints, ~50 numbers.

Prediction (:class:`HorizonPredictor`).  The same implicit (backward) Euler steps of the
lifted DAE as FeedRateMPC, ``substeps`` per sample, h = sample / substeps:

    G(w_j; x_{j-1}, v_k) = [ (x_j - x_{j-1}) - h xdot(x_j, z_j, u(v_k)) ;
                             alg(x_j, z_j, u(v_k)) ] = 0

in the scaled unknowns w_j = (x_j / x_scale, z_j / z_scale), solved per step by Newton's
method with the model's structured exact Jacobian (:attr:`MillModel.dae_jacobian`, 326 x 326
with 6.5k non-zeros on LKAB) factorised by a sparse LU (SuperLU, natural order); nothing dense
is built.  Each step starts from a first-order guess (the previous SQP iterate's trajectory
plus its sensitivities times the change of the moves; at a new sample, the previous
sample's trajectory shifted, plus the correction Newton made to the step before:
``carry_correction``), so one Jacobian and two residuals per step usually suffice
(simplified Newton: the Jacobian is refreshed only if the residual contracts slower than
``NEWTON_REFRESH_RATIO`` per iteration).  That Jacobian is the factorised one of the same
step in the prediction the guess came from when the guess lies within ``jacobian_reuse``
of its point (:mod:`estimation.implicit_euler`: the step Jacobian does not depend on the
previous state, nor on LKAB on feed, share or water): 908 instead of 2400 Jacobians over
the 72 steps of the LKAB loop (docs/mpc.md, "Step time").  Newton's iterates are projected onto x, z >= 0
(FeedRateMPC's bounds): the 5-minute implicit Euler equations also have roots with negative
hold-ups, and an extrapolated guess led plain Newton to one on LKAB (a prediction that
looked better than any physical one).  The outputs at the end of every sample are filling and
power (:meth:`MillModel.lifted_power_and_filling` of z), product passing at the spec size
(:meth:`MillModel.passing_at`), product rate and hold-up (:attr:`MillModel.outputs`).
:meth:`HorizonPredictor.casadi_function` builds the same prediction as one CasADi Function
through ``ca.rootfinder`` (newton or kinsol, same Jacobian), differentiable by CasADi; it
serves as the reference in the tests, but costs 100 ms per prediction with Jacobian on LKAB
against 21-27 ms for the numeric path (its Newton evaluates the 300k-instruction step
Jacobian in every iteration and again for the sensitivities).

Sensitivities.  By the implicit-function theorem, with A_j = dG/dw at the step's solution,

    dw_j/dV = A_j^{-1} ( [dx_{j-1}/dV ; 0] - dG/dv dv_k/dV ),

one back-substitution per move direction with the LU that Newton already has (columns of
future moves are zero and skipped).  The LU is the one of the last Jacobian evaluation,
which is at the converged point when the step started from an exact guess and within a
Newton step of it otherwise; with ``exact_sensitivities=True`` the Jacobian is re-evaluated
at the solution (the derivatives are then exact to round-off: see tests).

Optimisation: SQP on the condensed problem.  The NLP is FeedRateMPC's with the states
eliminated (the same objective, the same L1 + L2 slack penalties, the same constraints):

    minimise   phi(V) = f(V) + sum_j [ rho1 max(0, c_j(V)) + rho2 max(0, c_j(V))^2 ]
    subject to F_lo <= F_k <= F_hi, |F_k - F_{k-1}| <= dF_max (and the share's bounds/moves)

where f is the economic (or tracking) objective plus the move penalty - a quadratic in V -
and c_j are the output constraints in slack units (filling 1 %, power 100 kW, passing 1 %,
terminal 1 t/h), each <= 0 when met.  The optimal slack of a given V is max(0, c_j), so phi is
the NLP objective with its slacks eliminated and serves directly as the (exact-penalty)
merit function.  Each iteration solves the dense QP (qpOASES; ~50 variables and rows)

    min  f(V0) + grad f.d + d' H d / 2 + sum_j (rho1 e_j + rho2 e_j^2)
    s.t. c_j(V0) + dc_j/dV d <= e_j, e >= 0, the bounds and rate limits on V0 + d.

H starts as the objective's Hessian (exact for the economic objective and the move penalty,
Gauss-Newton for tracking) and gains the constraints' curvature by damped BFGS updates from
the Lagrangian's gradients at every trial point (the sensitivities come with each
prediction; the QP gives the multipliers) - without that curvature the iteration converged
linearly (10 - 30 iterations) wherever a soft constraint is violated at the optimum (its
multiplier, rho1 + 2 rho2 e, is ~100).  A step is accepted on an Armijo decrease of phi
relative to the QP's predicted decrease; when the full step is rejected, a watchdog takes
it anyway and asks for the decrease within ``watchdog_steps`` steps (else it returns and
backtracks): with rho1 far above the QP multipliers, a slightly curved active constraint
(the terminal condition) otherwise rejects every converging step (the Maratos effect).
Iterations stop when the QP predicts a decrease below ``tol_decrease`` with a step below
``tol_feed_tph``.  With ``rti=True`` one QP is solved per sample (real-time iteration: the
move is the QP's, from the linearisation at the shifted previous solution; its outcome is
``converged`` only when that QP's step passes the same test, else ``rti_step``:
:mod:`estimation.outcome`).

Measured on examples/lkab_ka2.toml (294 states, 12 samples of 5 min, scenario
silicate_ramp; benchmarks/bench_mpc.py, OPENBLAS_NUM_THREADS=1): the QP (49 variables, 49
rows) 0.8 ms; 2 - 4 SQP iterations per warm-started sample; first moves within 0.004 t/h of
FeedRateMPC's on 12 recorded closed-loop states, and FeedRateMPC's feed sequence to 0.05 t/h
in the 6 h loop.  Over the 72 states of that loop, every step converged (``bench_mpc.py
--step-time``, the 2 cores shared with other jobs, load average 3.7): CPU time per step
0.083 s median, 0.137 s p95, 0.163 s max (wall 0.133 / 0.231 / 0.284 s), against 0.127 /
0.197 / 0.216 s before the Jacobian reuse; docs/mpc.md, "Step time".  With Newton to 1e-8
and the compiled residual (``jit``; ``bench_mpc.py --skip-states --step-time``, load 12):
CPU 0.070 / 0.114 / 0.137 s against 0.086 / 0.138 / 0.172 s for the options before
(Newton to 1e-9, the residual in CasADi's virtual machine), timed alternately, the same
201 SQP iterations, every step converged, first moves within 6e-8 t/h.
Since issue 21's third step-time session a warm step first solves one QP on the previous
sample's prediction linearised to the new estimates (``linear_start``: the shifted start is
far from the new optimum when the estimate has moved; that QP takes the large first step
without a simulation): CPU 0.046 / 0.083 / 0.111 s (p50 / p95 / max) against 0.067 / 0.120 /
0.162 s without it, timed alternately (load 2.1), 137 instead of 201 SQP iterations, every
step converged, the merits within 8.6e-5 (below ``tol_decrease``), the first moves within
0.024 t/h (the stopping rule's resolution: the controller without it moves its own by 0.027
t/h when its test is tightened to 0.001 t/h).
The SQP iteration itself (acceptance, watchdog, line search, limits, the step's outcome)
is :mod:`ocp.sqp`, shared with :mod:`ocp.multistage`.

References: Diehl, M., Bock, H.G. and Schloeder, J.P. (2005), A real-time iteration scheme
for nonlinear optimization in optimal feedback control, SIAM J. Control Optim. 43, 1714-1736;
Nocedal, J. and Wright, S.J. (2006), Numerical Optimization, 2nd ed., Springer, ch. 18
(SQP, l1 merit functions, the elastic-mode QP); Fletcher, R. (1985), An l1 penalty method for
nonlinear constraints; Rawlings, Mayne and Diehl (2017), Model Predictive Control, section 8.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import casadi as ca
import numpy as np

from estimation.outcome import StepOutcome
from gtmms_casadi import validation as check
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver

from .condensed_start import SampleStart
from .controls import MV_NAMES, ManipulatedVariable
from .mpc import CONSTRAINTS, MPCSettings, MPCStep
from .prediction import NEWTON_REFRESH_RATIO, OUTPUTS, HorizonPredictor, Prediction  # noqa: F401 (re-exported)
from .sqp import SQPProblem, SQPRun, done, iterate, outcome


def _not_applied_message(who: str, out: StepOutcome) -> str:
    """The SolverError message of a step whose move may not be applied, in the mill's terms."""
    why = {"deadline": "was cut by the deadline (time_limit_s)",
           "iteration_limit": "reached the iteration limit (max_iter)",
           "line_search_failed": "found no step that lowers its merit (line search failed)",
           "qp_failed": "failed in its QP", "rti_step": "made a real-time iteration"}
    return (f"{who}: the feed-rate move was not found - the SQP {why.get(out.status, out.status)}"
            f" after {out.iterations} iteration(s); unconverged moves are not applied "
            "(accept_unconverged=False)" if out.status != "qp_failed" else
            f"{who}: the feed-rate move was not found - the SQP failed in its QP after "
            f"{out.iterations} iteration(s) ({out.message})")

#: Slack units of the output constraints (as FeedRateMPC: 1 % filling, 100 kW, 1 % passing,
#: 1 t/h), in the order of ocp.mpc.CONSTRAINTS.
SLACK_UNIT = np.array([0.01, 100.0, 0.01, 1.0])
#: The rows of another mill of a circuit (``MPCSettings.mill_limits``): kind -> (the
#: predictor's output, the limit's key, slack unit: 100 kW, 1 % filling as the own mill's).
MILL_ROWS = {"mill_power": ("power_kw", "max_power_kw", 100.0),
             "mill_filling": ("filling", "max_filling", 0.01)}

#: QP solvers shipped in the CasADi wheel and their options (``CondensedOptions.qp_solver``);
#: benchmarks/bench_mpc.py --qp compares them.
QP_SOLVER_OPTIONS = {
    "qpoases": {"printLevel": "none", "sparse": False, "schur": False,
                "hessian_type": "posdef", "enableRegularisation": False,
                "error_on_fail": False},
    "daqp": {"error_on_fail": False},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 20000,
                      "polish": True}, "warm_start_primal": True, "error_on_fail": False},
    # (hpipm is left out: CasADi's interface takes only OCP-structured QPs)
    "qrqp": {"print_iter": False, "print_header": False, "max_iter": 1000,
             "error_on_fail": False},
    "highs": {"highs": {"output_flag": False}, "error_on_fail": False},
    "proxqp": {"proxqp": {"eps_abs": 1e-9}, "error_on_fail": False},
    "piqp": {"error_on_fail": False},
}


def row_key(row) -> str:
    """The slack key of a constraint row: its kind (ocp.mpc.CONSTRAINTS), or
    "mill_power:<mill>" (kW) / "mill_filling:<mill>" (-) for another mill of a circuit."""
    return row[0] if len(row) == 2 else f"{row[0]}:{row[2]}"


def _constraint_row(row, r: int, outputs, mill_limits: dict) -> tuple:
    """(limit index, output column, sign, slack unit, fixed limit) of constraint row ``row``
    (number r): the own mill's and the product's rows index their limit in
    ocp.mpc.CONSTRAINTS (the closed loop's bias applies); another mill's power (kW) or
    filling, <= its ``mill_limits`` entry, is limit len(CONSTRAINTS) + r, fixed (no bias:
    the other mills are not measured)."""
    kind = row[0]
    if kind in MILL_ROWS:
        out, key, unit = MILL_ROWS[kind]
        return (len(CONSTRAINTS) + r, outputs.index(f"{out}:{row[2]}"), 1.0, unit,
                float(mill_limits[row[2]][key]))
    i = CONSTRAINTS.index(kind)
    column = {"filling": 0, "power": 1, "product": 2, "terminal": 3}[kind]
    sign = {"filling": 1.0, "power": 1.0, "product": -1.0, "terminal": -1.0}[kind]
    return i, column, sign, SLACK_UNIT[i], 0.0


@dataclass
class CondensedOptions:
    """How the condensed controller iterates (see the module docstring).

    qp_solver: a key of :data:`QP_SOLVER_OPTIONS` (``qp_options`` are merged into its options).
    max_iter: SQP iterations (QPs) per sample (a step stopped by it: ``iteration_limit``).
    time_limit_s: the deadline (s of wall time): no new iteration after it (the step is then
        ``deadline``, see ``accept_unconverged``); None (default): no deadline, every step
        runs to convergence or ``max_iter`` (docs/mpc.md says why).
    tol_feed_tph, tol_share, tol_decrease: converged when the QP predicts a merit decrease
        below ``tol_decrease`` (1e-4: the merit of 1e-4 feed_max_tph more mean feed, 0.065
        t/h on LKAB, or of 1e-6 of a slack unit) and moves no feed by more than
        ``tol_feed_tph`` (t/h) and no share by more than ``tol_share``; or when the
        predicted decrease is below 1 % of ``tol_decrease`` (a flat merit: moves that
        change nothing).
    rti: real-time iteration, one QP per sample.
    blocking: move blocking, the lengths (samples) of the blocks of constant moves, summing
        to the horizon; None = one move per sample.
    newton_tol: max |G| of a converged implicit-Euler step (scaled residual: a relative
        error of the hold-ups' balance over a step); 1e-8 (before issue 21's step-time work
        1e-9: over the 72 steps of the LKAB loop the first moves agree to 6e-8 t/h, with
        1000 of 8400 residual evaluations fewer); newton_max_iter.
    exact_sensitivities: re-evaluate the step Jacobian at the converged point for the
        sensitivities (otherwise the last Newton Jacobian, within a step of it).
    hessian: "gauss-newton" uses the objective's Hessian (exact, or Gauss-Newton for
        tracking) and leaves out the constraints' curvature; "bfgs" starts from it and adds
        that curvature by damped BFGS updates of the moves' block from the Lagrangian's
        gradients (the QP's multipliers), within the sample.
    second_order_correction: when the full step is rejected, try the least-norm
        correction that restores the active rows at their true values (one prediction).
    watchdog, watchdog_steps: when the full step is rejected, take it anyway and require
        the merit decrease within ``watchdog_steps`` full steps (each lowering the merit
        after the first), else return and backtrack (then no more watchdog in the sample).
    accept_unconverged: with True an iterate that hit max_iter or time_limit_s (or whose
        line search failed) is applied (its outcome says so and the closed loop counts it):
        it satisfies the hard limits and its merit is at most the warm start's.  With False
        (default), and always after a QP failure, the step is not applied (SolverError
        unless raise_on_failure=False; the closed loop holds the move).  Statuses:
        :mod:`estimation.outcome`.
    armijo: sufficient-decrease fraction of the line search; min_step: its smallest step.
    jacobian_reuse: Newton of an implicit-Euler step starts from the factorised Jacobian of
        the same step in the prediction its guess comes from (the SQP's base iterate's, or
        the previous sample's shifted by a sample) when the guess lies within this distance
        of that Jacobian's point (max norm of the scaled hold-ups and aggregates; the inputs
        the Jacobian depends on - on LKAB the speed alone - within it, relative), instead of
        a new Jacobian at the guess (:mod:`estimation.implicit_euler`); its sensitivities
        then come from that LU.  None: a new Jacobian at every step's guess (the controller
        before the step-time work of issue 21, kept for comparison: benchmarks/bench_mpc.py
        --step-time --variants "before (866eb9e),today").  Default 0.01 (docs/mpc.md, "Step time").
    carry_correction: at a new sample, start each step's Newton from its shifted guess plus
        the correction Newton made to the previous step's guess (the state estimate's
        correction persists over a step in the slow hold-ups): 5.3 -> 4.9 Newton iterations
        per step on LKAB.  False: from the shifted guess.
    newton_refresh_ratio: Newton refreshes its Jacobian when the residual contracts slower
        than this per iteration (:data:`estimation.implicit_euler.NEWTON_REFRESH_RATIO`).
    final_jacobian_tol: if set, a QP that passes the convergence test at an iterate whose
        sensitivities came from a Jacobian farther than this from its step's solution
        (:attr:`ocp.prediction.Prediction.lu_distance`) is redone with Jacobians at the
        solutions (one more prediction, without Newton iterations) before the step is called
        converged.  None (default): the test is made with the sensitivities the iterate has.
    jit: the implicit-Euler residual compiled by gcc (:mod:`estimation.implicit_euler`,
        "Compiled residual"; cached on disk by the hash of its C source): the same moves to
        the bit, the step ~13 % less CPU on LKAB (bench_mpc.py --step-time), for one
        compile per model, parameter set and machine (14-70 s on LKAB, by the load; the
        parameters are constants of the C: the multi-stage tree's hardness branches compile
        one library each).  Default False.
    linear_start: at a warm sample (not with ``rti``), before the first prediction, one QP
        on the previous sample's prediction linearised to the new state and disturbance
        estimates (:meth:`ocp.prediction.HorizonPredictor.linearised`: a back-substitution
        per step, no simulation) moves the first iterate; the SQP starts there with the same
        tests (a failed QP or prediction there: from the shifted moves).  On the LKAB loop
        137 instead of 201 SQP iterations and 2805 instead of 7374 residuals over the 72
        steps, the CPU time per step about 31 % less, the merits within 8.6e-5 of the
        controller without it (docs/mpc.md, "Step time").  Default True.
    """

    qp_solver: str = "qpoases"
    qp_options: dict = field(default_factory=dict)
    max_iter: int = 15
    time_limit_s: float | None = None
    tol_feed_tph: float = 0.05
    tol_share: float = 1e-4
    tol_decrease: float = 1e-4
    rti: bool = False
    blocking: list | None = None
    newton_tol: float = 1e-8
    newton_max_iter: int = 40
    exact_sensitivities: bool = False
    hessian: str = "bfgs"
    second_order_correction: bool = False
    watchdog: bool = True
    watchdog_steps: int = 3
    accept_unconverged: bool = False
    armijo: float = 1e-2
    min_step: float = 1.0 / 64
    jacobian_reuse: float | None = 0.01
    carry_correction: bool = True
    newton_refresh_ratio: float = NEWTON_REFRESH_RATIO
    final_jacobian_tol: float | None = None
    jit: bool = False
    linear_start: bool = True

    def __post_init__(self):
        if self.qp_solver not in QP_SOLVER_OPTIONS:
            raise InputError(f"qp_solver must be one of {sorted(QP_SOLVER_OPTIONS)}, got "
                             f"{self.qp_solver!r}")
        if self.hessian not in ("bfgs", "gauss-newton"):
            raise InputError(f"hessian must be 'bfgs' or 'gauss-newton', got {self.hessian!r}")
        for name in ("max_iter", "newton_max_iter", "watchdog_steps"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise InputError(f"{name} must be an integer >= 1, got {v}")
        for name in ("tol_feed_tph", "tol_share", "newton_tol"):
            check.positive(getattr(self, name), name)
        if self.time_limit_s is not None:
            check.positive(self.time_limit_s, "time_limit_s", "s")
        if not isinstance(self.accept_unconverged, bool):
            raise InputError(f"accept_unconverged must be true or false, got "
                             f"{self.accept_unconverged!r}")
        check.non_negative(self.tol_decrease, "tol_decrease")
        check.in_range(self.armijo, "armijo", 0.0, 0.5, open_low=True, open_high=True)
        check.in_range(self.min_step, "min_step", 0.0, 1.0, open_low=True)
        for name in ("jacobian_reuse", "final_jacobian_tol"):
            if getattr(self, name) is not None:
                check.positive(getattr(self, name), name)
        check.in_range(self.newton_refresh_ratio, "newton_refresh_ratio", 0.0, 1.0,
                       open_low=True, open_high=True)
        for name in ("carry_correction", "jit", "linear_start"):
            if not isinstance(getattr(self, name), bool):
                raise InputError(f"{name} must be true or false, got "
                                 f"{getattr(self, name)!r}")


def _damped_bfgs(H, s, y):
    """Powell-damped BFGS update of a positive definite H with step s and gradient change
    y (Nocedal and Wright 2006, procedure 18.2): stays positive definite."""
    Hs = H @ s
    sHs = float(s @ Hs)
    if not np.isfinite(sHs) or sHs <= 1e-14 * max(1.0, float(np.max(np.abs(H)))):
        return H
    sy = float(s @ y)
    if sy < 0.2 * sHs:
        theta = 0.8 * sHs / (sHs - sy)
        y = theta * y + (1.0 - theta) * Hs
        sy = float(s @ y)
    return H - np.outer(Hs, Hs) / sHs + np.outer(y, y) / sy


@dataclass
class _QPStep:
    """The QP's step from an iterate: the QP data, its solution q, the output rows'
    multipliers mu, the change of the moves dV, the predicted merit decrease, and whether
    dV is within the step tolerances."""

    data: dict
    q: np.ndarray
    mu: np.ndarray
    dV: np.ndarray
    decrease: float
    small: bool
    grad_l0: np.ndarray | None = None   # the Lagrangian's gradient at the QP's point


class CondensedMPC(SampleStart, SQPProblem):
    """Condensed NMPC on feed rate (and optionally feed blend): the interface of
    :class:`ocp.mpc.FeedRateMPC` (constructor, :meth:`step` -> :class:`ocp.mpc.MPCStep`,
    :meth:`reset`, :meth:`describe`), solved by SQP on the moves (module docstring).

    Parameters
    ----------
    model: the controller's :class:`MillModel`.
    settings: :class:`ocp.mpc.MPCSettings` (``ipopt_options`` are ignored).
    p: model parameter values (default: the config's).
    reference: a steady state of ``model`` (variable scaling and the first guess).
    options: :class:`CondensedOptions` (or a dict of its fields).
    """

    def __init__(self, model: MillModel, settings: MPCSettings | None = None, p=None,
                 reference=None, *, options: CondensedOptions | dict | None = None):
        t0 = time.perf_counter()
        self.model = m = model
        self.settings = s = settings or MPCSettings()
        if isinstance(options, dict):
            options = CondensedOptions(**options)
        self.options = o = options or CondensedOptions()
        self.component = s.share_component or m.components[-1]
        m.layout.component_index(self.component)
        self.p = m.parameter_values() if p is None else np.asarray(p, dtype=float)
        cfg = m.config
        self.water_ratio = (cfg.feed["water_tph"] / cfg.feed["rate_tph"]
                            if cfg.feed["rate_tph"] > 0 else 0.0)
        self.speed = cfg.mill.speed_fraction
        self.max_power_kw = (cfg.mill.installed_power_kw if s.max_power_kw is None
                             else s.max_power_kw)   # a limit given is the limit
        if s.product_size_mm is not None:
            m.passing_at(np.zeros(m.sizes.n), s.product_size_mm)  # range check
        if reference is None:
            reference = SteadyStateSolver(m).solve()
        self.reference = reference
        self.nx, self.nz = m.layout.state.size, m.layout.lifted.size
        self.x_scale = np.maximum(np.abs(reference.x), 1e-4 * max(np.max(reference.x), 1.0))
        self.z_scale = np.maximum(np.abs(reference.z),
                                  1e-4 * max(np.max(np.abs(reference.z)), 1.0))
        N = s.intervals
        self.mvs = self._manipulated_variables()
        self.nv = len(self.mvs)
        blocks = list(o.blocking) if o.blocking is not None else [1] * N
        if any(int(b) != b or b < 1 for b in blocks) or sum(blocks) != N:
            raise InputError(f"blocking {blocks}: positive integers summing to the horizon "
                             f"({N} samples)")
        self.blocks = blocks
        self.nb = nb = len(blocks)
        B = np.zeros((N, nb))
        start = 0
        for b, length in enumerate(blocks):
            B[start:start + length, b] = 1.0
            start += length
        self.B = B
        self.block_start = np.cumsum([0] + blocks[:-1])
        t_pred = time.perf_counter()
        self.predictor = self.make_predictor(self.p)
        self.predictor_build_s = time.perf_counter() - t_pred
        self._build_qp()
        self._objective_scales(reference)
        self._warm = None
        self.build_s = time.perf_counter() - t0

    def make_predictor(self, p) -> HorizonPredictor:
        """The horizon predictor of this controller's settings and options at parameters
        ``p`` (the multi-stage tree builds one per hardness branch with it)."""
        s, o = self.settings, self.options
        pr = HorizonPredictor(
            self.model, p, self.x_scale, self.z_scale, sample_h=s.sample_h,
            substeps=s.substeps, intervals=s.intervals, component=self.component,
            water_ratio=self.water_ratio, speed=self.speed, product_size_mm=s.product_size_mm,
            product_component=s.product_component, mv_columns=[mv.column for mv in self.mvs],
            target_size_mm=s.setpoint if s.objective_kind == "p80" else None,
            extra_outputs=tuple(s.mill_limits), newton_tol=o.newton_tol, newton_max_iter=o.newton_max_iter,
            exact_sensitivities=o.exact_sensitivities, jit=o.jit)
        pr.core.refresh_ratio = o.newton_refresh_ratio
        return pr

    def _objective_scales(self, reference):
        """The normalisers of the output objectives: the tracked output's column and scale
        (10 % of the installed power or of the reference hold-up, or 1 % passing, gives a
        unit of merit per horizon) and the reference specific energy (kWh/t)."""
        kind = self.settings.objective_kind
        self._sp = 0.0
        self._tracked = {"power": (1, max(self.max_power_kw, 1.0)),
                         "load": (4, max(abs(reference.holdup_t()), 1.0)),
                         "p80": (5, 1.0)}.get(kind)
        feed = float(reference.feed_rate_tph)
        power = float(reference.outputs["power_kw"])
        self._se_ref = max(power / max(feed, 1e-6), 1e-6)

    def _manipulated_variables(self) -> list[ManipulatedVariable]:
        """The settings' manipulated variables, in plan-column order, with their decision
        scales (feed by its bound), bounds, rate limits and move weights."""
        from gtmms_casadi.config import check_speed_fraction

        s = self.settings
        power_model = self.model.config.power.model
        spec = {"feed_rate": (s.feed_max_tph, s.feed_min_tph, s.feed_max_tph,
                              s.feed_step_tph, s.move_weight),
                "share": (1.0, s.share_min, s.share_max, s.share_step, s.share_move_weight),
                "speed": (1.0, s.speed_min, s.speed_max, s.speed_step, s.speed_move_weight),
                "water": (1.0, s.water_min, s.water_max, s.water_step, s.water_move_weight)}
        if "speed" in s.manipulated:
            check_speed_fraction(s.speed_min, power_model, key="speed_min")
            check_speed_fraction(s.speed_max, power_model, key="speed_max")
        return [ManipulatedVariable(name, MV_NAMES.index(name), *spec[name])
                for name in MV_NAMES if name in s.manipulated]

    def _mv(self, name):
        """(index among the manipulated variables, the variable) or (None, None)."""
        for i, mv in enumerate(self.mvs):
            if mv.name == name:
                return i, mv
        return None, None

    def _block(self, i):
        """The slice of manipulated variable i's block moves in the decision vector."""
        return slice(i * self.nb, (i + 1) * self.nb)

    # ------------------------------------------------------------------ the QP
    def _build_qp(self):
        """Constant parts of the QP in q = [V (nb per manipulated variable), e (slacks)] and
        the dense conic solver.  V = move / scale: feed / feed_max_tph (as FeedRateMPC's w),
        the planned share, speed and water as they are."""
        s, o, N, nb, nv = self.settings, self.options, self.settings.intervals, self.nb, self.nv
        self.F_ref = s.feed_max_tph
        # constraint rows present (slack per row): (kind, sample)
        rows = [("filling", k) for k in range(N)] + [("power", k) for k in range(N)]
        if s.product_size_mm is not None:
            rows += [("product", k) for k in range(N)]
        if s.terminal:
            rows.append(("terminal", N - 1))
        # the other mills of a circuit: (kind, sample, mill) per limit given
        for name, lim in s.mill_limits.items():
            rows += [(kind, k, name) for kind, (_, key, _) in MILL_ROWS.items()
                     if lim.get(key) is not None for k in range(N)]
        self.rows = rows
        self._row_arrays(rows)
        self.ne = ne = len(rows)
        self.nV = nV = nb * nv
        self.nq = nV + ne
        D = np.eye(N) - np.eye(N, k=-1)              # (D F)_k = F_k - F_{k-1} (+ F_0 term)
        DB = D @ self.B
        keep = np.flatnonzero(np.any(np.abs(DB) > 0, axis=1))   # block starts
        self.DB = DB
        self.rate_rows = keep
        H = np.zeros((self.nq, self.nq))
        for i, mv in enumerate(self.mvs):
            b = self._block(i)
            H[b, b] = 2.0 * mv.weight / mv.step ** 2 * mv.scale ** 2 * DB.T @ DB
        H[nV:, nV:] = 2.0 * s.slack_l2 * np.eye(ne)
        # a tiny proximal term keeps the Hessian definite when a weight is zero
        H[np.diag_indices(self.nq)] += 1e-10
        self.H_const = H
        n_rate = len(keep) * nv
        self.n_rows = n_rate + ne
        self.qp_solver_name = o.qp_solver
        opts = dict(QP_SOLVER_OPTIONS[o.qp_solver])
        for k, v in (o.qp_options or {}).items():
            if isinstance(v, dict) and isinstance(opts.get(k), dict):
                opts[k] = {**opts[k], **v}
            else:
                opts[k] = v
        self.qp_options = opts
        from gtmms_casadi.quiet import silence_c_stdout

        with silence_c_stdout():   # qpOASES prints its licence banner at construction
            self.qp = ca.conic("cmpc_qp", o.qp_solver,
                               {"h": ca.Sparsity.dense(self.nq, self.nq),
                                "a": ca.Sparsity.dense(self.n_rows, self.nq)}, opts)

    def _row_arrays(self, rows):
        """Per output row its sample, output column (of Prediction.y), sign over its slack
        unit, slack unit, limit index (of ocp.mpc.CONSTRAINTS; a mill row r of a circuit:
        len(CONSTRAINTS) + r, its limit in ``_fixed_limits[r]``) and the slack keys
        (:func:`row_key`): :meth:`_violations` vectorised (:func:`_constraint_row`)."""
        spec = [_constraint_row(row, r, self.predictor.outputs, self.settings.mill_limits)
                for r, row in enumerate(rows)]
        kinds, cols, signs, units, fixed = (np.array(a, dtype=float) for a in zip(*spec))
        self._row_kind = kinds.astype(int)
        self._row_k = np.array([row[1] for row in rows], dtype=int)
        self._row_o = cols.astype(int)
        self._row_unit, self._fixed_limits = units, fixed
        self._row_sign = signs / units
        self._terminal = np.flatnonzero(self._row_kind == CONSTRAINTS.index("terminal"))
        self.slack_keys = tuple(dict.fromkeys([*CONSTRAINTS, *map(row_key, rows)]))

    def _plan(self, V, ctx) -> np.ndarray:
        """The (N, 4) per-sample move plan (feed t/h, planned share, speed, water t/t) of the
        block moves V; the variables not manipulated at their fixed values (``ctx``)."""
        plan = np.tile(ctx["fixed"], (self.settings.intervals, 1))
        for i, mv in enumerate(self.mvs):
            plan[:, mv.column] = mv.scale * (self.B @ V[self._block(i)])
        return plan

    def _previous(self, ctx) -> np.ndarray:
        """The moves in force (the last sample's) of the manipulated variables."""
        return np.array([ctx["u_prev"][mv.column] for mv in self.mvs])

    def _quadratic_objective(self, V, ctx):
        """Move penalty + throughput term of block moves V (exact; FeedRateMPC's f without
        the slacks and the output terms)."""
        s, N = self.settings, self.settings.intervals
        plan = self._plan(V, ctx)
        f = 0.0
        for mv, prev in zip(self.mvs, self._previous(ctx)):
            d = np.diff(np.concatenate([[prev], plan[:, mv.column]]))
            f += mv.weight * np.sum((d / mv.step) ** 2)
        if s.objective_kind == "throughput":
            f -= np.sum(plan[:, 0] / self.F_ref) / N
        return f

    def _dY_dV(self, pred: Prediction) -> np.ndarray:
        """(N, outputs, nV) derivatives of the predicted outputs in the block moves."""
        nv, N = self.nv, self.settings.intervals
        out = np.zeros((N, pred.dy.shape[1], self.nV))
        for i, mv in enumerate(self.mvs):
            out[:, :, self._block(i)] = np.einsum("kon,nb->kob", pred.dy[:, :, i::nv],
                                                  self.B) * mv.scale
        return out

    def _output_objective(self, pred: Prediction, V, ctx, derivatives: bool):
        """The objective's terms in the predicted outputs: (value, gradient in V, Hessian
        model in V) - tracking by Gauss-Newton, specific energy with no curvature (the
        damped BFGS supplies it) - or zeros for the throughput objective."""
        s, N, nV = self.settings, self.settings.intervals, self.nV
        kind = s.objective_kind
        if kind == "throughput":
            return 0.0, np.zeros(nV), np.zeros((nV, nV))
        Y = pred.y
        dY = self._dY_dV(pred) if derivatives else None
        if kind == "specific_energy":
            feed = np.maximum(self._plan(V, ctx)[:, 0], 1e-6)
            se = Y[:, 1] / feed / self._se_ref
            f = float(np.sum(se)) / N
            if not derivatives:
                return f, None, None
            g = np.sum(dY[:, 1, :] / feed[:, None], axis=0) / self._se_ref / N
            i, mv = self._mv("feed_rate")
            if mv is not None:
                g[self._block(i)] -= (self.B.T @ (Y[:, 1] / feed ** 2)) * mv.scale \
                    / self._se_ref / N
            return f, g, np.zeros((nV, nV))
        o, scale = self._tracked
        r = (Y[:, o] - self._sp) / scale * 10 / np.sqrt(N)
        if not derivatives:
            return float(r @ r), None, None
        Jr = dY[:, o, :] / scale * 10 / np.sqrt(N)
        return float(r @ r), 2.0 * Jr.T @ r, 2.0 * Jr.T @ Jr

    def _violations(self, pred: Prediction, V, ctx, with_jacobian: bool):
        """c (ne,) in slack units (<= 0: met) and dc/dV (ne, nV)."""
        s = self.settings
        Y = pred.y
        bias = ctx["bias"]
        feed = self._plan(V, ctx)[:, 0]
        dYV = self._dY_dV(pred) if with_jacobian else None
        i_feed, mv_feed = self._mv("feed_rate")
        # c = sign (y - limit) / unit, the limits with the bias; the terminal row (the feed
        # does not exceed the product: load not rising) c = (F_k - product_k) / unit
        limits = np.concatenate([[s.max_filling - bias[0], self.max_power_kw - bias[1],
                                  s.product_passing - bias[2], 0.0], self._fixed_limits])
        k, o, sign = self._row_k, self._row_o, self._row_sign
        c = sign * (Y[k, o] - limits[self._row_kind])
        t = self._terminal
        if t.size:
            c[t] = (feed[k[t]] - Y[k[t], 3]) / SLACK_UNIT[3]
        J = None
        if with_jacobian:
            J = sign[:, None] * dYV[k, o]
            if t.size and mv_feed is not None:
                J[np.ix_(t, np.arange(self.nV)[self._block(i_feed)])] += (
                    mv_feed.scale * self.B[k[t]] / SLACK_UNIT[3])
        return c, J

    def _merit(self, pred: Prediction, V, ctx):
        s = self.settings
        c, _ = self._violations(pred, V, ctx, False)
        e = np.maximum(c, 0.0)
        f = self._quadratic_objective(V, ctx) + self._output_objective(pred, V, ctx, False)[0]
        return f + s.slack_l1 * np.sum(e) + s.slack_l2 * np.sum(e ** 2), e

    def _bounds(self, ctx):
        lbq = np.zeros(self.nq)
        ubq = np.full(self.nq, np.inf)
        for i, mv in enumerate(self.mvs):
            lo, hi = ((ctx["share_lo"], ctx["share_hi"]) if mv.name == "share"
                      else (mv.lower, mv.upper))
            lbq[self._block(i)], ubq[self._block(i)] = lo / mv.scale, hi / mv.scale
        return lbq, ubq

    def _project(self, V, ctx):
        """The nearest-by-sweep move plan that meets the bounds and the rate limits."""
        lbq, ubq = self._bounds(ctx)
        V = np.clip(V, lbq[:self.nV], ubq[:self.nV])
        for i, (mv, prev) in enumerate(zip(self.mvs, self._previous(ctx))):
            prev, step = prev / mv.scale, mv.step / mv.scale
            for j in range(i * self.nb, (i + 1) * self.nb):
                V[j] = np.clip(V[j], max(prev - step, lbq[j]), min(prev + step, ubq[j]))
                prev = V[j]
        return V

    def _qp_data(self, V0, pred, ctx) -> dict:
        """The QP at V0: Hessian and gradient of the objective (exact for the throughput
        objective and the move penalties, Gauss-Newton for tracking, none for specific
        energy but what the BFGS updates add), the rows, and the objective's gradient at V0
        (for the quasi-Newton update)."""
        s, nV, ne, N = self.settings, self.nV, self.ne, self.settings.intervals
        c0, Jc = self._violations(pred, V0, ctx, True)
        H = self.H_const.copy()
        g = np.zeros(self.nq)
        # move penalties: w |scale DB V_i + c_i|^2 / step^2, c_i = -(move in force) at k = 0
        prev = self._previous(ctx)
        for i, mv in enumerate(self.mvs):
            c = np.zeros(N)
            c[0] = -prev[i]
            g[self._block(i)] = 2.0 * mv.weight / mv.step ** 2 * mv.scale * self.DB.T @ c
        if s.objective_kind == "throughput":
            g[self._block(0)] -= self.B.sum(axis=0) / N     # feed_rate is the first MV
        f_out, g_out, H_out = self._output_objective(pred, V0, ctx, True)
        H[:nV, :nV] += H_out
        g[:nV] += g_out - H_out @ V0
        g[nV:] = s.slack_l1
        # rows: rate limits, then linearised output constraints  Jc V - e <= Jc V0 - c0
        rr = self.rate_rows
        A = np.zeros((self.n_rows, self.nq))
        lba = np.full(self.n_rows, -np.inf)
        uba = np.zeros(self.n_rows)
        nr, off = len(rr), 0
        first = np.zeros(len(rr))
        first[rr == 0] = 1.0                       # the first sample's move from the last
        for i, mv in enumerate(self.mvs):
            A[off:off + nr, self._block(i)] = mv.scale * self.DB[rr] / mv.step
            lba[off:off + nr] = -1.0 + first * prev[i] / mv.step
            uba[off:off + nr] = 1.0 + first * prev[i] / mv.step
            off += nr
        A[off:, :nV] = Jc
        A[off:, nV:] = -np.eye(ne)
        uba[off:] = Jc @ V0 - c0
        return {"H": H, "g": g, "A": A, "lba": lba, "uba": uba, "c0": c0, "Jc": Jc,
                "row0": off, "grad_f": H[:nV, :nV] @ V0 + g[:nV], "V0": V0, "f_out": f_out}

    def _qp_solve(self, data, ctx, Hv=None, c_at_v0=None):
        """Solve the QP (with ``Hv`` in place of the objective's Hessian in the moves, a
        quasi-Newton matrix): (q, model merit at q, multipliers of the output rows).
        ``c_at_v0`` replaces the constraint values at V0 (second-order correction)."""
        s, nV = self.settings, self.nV
        H, g, V0, c0 = data["H"], data["g"], data["V0"], data["c0"]
        uba = data["uba"]
        if c_at_v0 is not None:
            uba = uba.copy()
            uba[data["row0"]:] = data["Jc"] @ V0 - c_at_v0
            c0 = c_at_v0
        if Hv is not None:
            # the same gradient at V0 with another Hessian: g = grad f(V0) - Hv V0
            H, g = H.copy(), g.copy()
            H[:nV, :nV] = Hv
            g[:nV] = data["grad_f"] - Hv @ V0
        lbq, ubq = self._bounds(ctx)
        q0 = np.concatenate([V0, np.maximum(c0, 0.0)])
        t0 = time.perf_counter()
        sol = self.qp(h=H, g=g, a=data["A"], lba=data["lba"], uba=uba,
                      lbx=lbq, ubx=ubq, x0=q0)
        self._qp_times.append(time.perf_counter() - t0)
        st = self.qp.stats()
        q = np.array(sol["x"].full()).ravel()
        ok = bool(st.get("success", True)) and np.all(np.isfinite(q))
        if not ok:
            raise SolverError(f"condensed MPC: the QP solver {self.qp_solver_name} failed "
                              f"({st.get('return_status', '?')})",
                              str(st.get("return_status", "qp_failed")), st)
        q[:nV] = np.clip(q[:nV], lbq[:nV], ubq[:nV])
        mu = np.maximum(np.array(sol["lam_a"].full()).ravel()[data["row0"]:], 0.0)
        d, e = q[:nV] - V0, np.maximum(q[nV:], 0.0)
        # the QP's model of the merit: f(V0) + grad f.d + d'Hd/2 + the slacks' penalties
        f0 = self._quadratic_objective(V0, ctx) + data["f_out"]
        model = (f0 + data["grad_f"] @ d + 0.5 * d @ H[:nV, :nV] @ d
                 + s.slack_l1 * np.sum(e) + s.slack_l2 * np.sum(e ** 2))
        return q, model, mu

    def _correction(self, data, q, c_t, ctx):
        """Second-order correction of the QP step q: the least-norm change of the moves
        that brings the QP's active output rows from their values at the step (c_t) to
        the QP's linearised values, with the active rate limits and bounds kept
        (Nocedal and Wright 2006, eq. 18.51)."""
        nV, row0 = self.nV, data["row0"]
        A, V0 = data["A"], data["V0"]
        V, e = q[:nV], q[nV:]
        Jc = data["Jc"]
        lin = Jc @ (V - V0) + data["c0"]                 # the QP's model of c at the step
        act = np.flatnonzero(np.abs(lin - e) <= 1e-7 * (1.0 + np.abs(e)))
        rows = [Jc[act]]
        rhs = [lin[act] - c_t[act]]
        Ar = A[:row0, :nV]
        if row0:
            val = Ar @ V
            tight = np.flatnonzero((np.abs(val - data["uba"][:row0]) <= 1e-9) |
                                   (np.abs(val - data["lba"][:row0]) <= 1e-9))
            rows.append(Ar[tight])
            rhs.append(np.zeros(tight.size))
        lbq, ubq = self._bounds(ctx)
        fixed = np.flatnonzero((np.abs(V - lbq[:nV]) <= 1e-9) | (np.abs(V - ubq[:nV]) <= 1e-9))
        rows.append(np.eye(nV)[fixed])
        rhs.append(np.zeros(fixed.size))
        C, r = np.vstack(rows), np.concatenate(rhs)
        if C.shape[0] == 0 or act.size == 0:
            return V
        delta = np.linalg.lstsq(C, r, rcond=1e-10)[0]
        return self._project(V + delta, ctx)

    # ------------------------------------------------------------------ solving
    def _shift(self, V):
        """Shift block moves by one sample (drop the first sample, repeat the last)."""
        out = []
        for i in range(self.nv):
            a = self.B @ V[self._block(i)]
            a = np.concatenate([a[1:], a[-1:]])
            out.append(a[self.block_start])
        return np.concatenate(out)

    def _context(self, u_prev, share_bounds, bias, setpoint, d_hat) -> dict:
        """The step's data: the moves in force (feed, planned share, speed, water), share
        bounds, output biases and the tracking set-point, checked."""
        s = self.settings
        u_prev = np.asarray(u_prev, dtype=float).ravel()
        if u_prev.size == 2:            # (feed, share): speed and water as configured
            u_prev = np.concatenate([u_prev, [self.speed, self.water_ratio]])
        if u_prev.size != 4 or not np.all(np.isfinite(u_prev)):
            raise InputError("u_prev must be (feed t/h, share) or (feed, share, speed, "
                             f"water t/t) of finite values, got {u_prev.tolist()}")
        if share_bounds is None:
            share_bounds = ((s.share_min, s.share_max) if s.blend_control
                            else (u_prev[1], u_prev[1]))
        lo, hi = float(share_bounds[0]), float(share_bounds[1])
        if s.blend_control and lo > hi + 1e-12:
            raise InputError(f"share bounds: lower {lo} above upper {hi}")
        kind = s.objective_kind
        if kind == "p80":
            if setpoint is not None and abs(setpoint - s.setpoint) > 1e-12:
                raise InputError("the P80 set-point is fixed when the controller is built "
                                 f"({s.setpoint} mm)")
            self._sp = 0.8                   # passing at the set-point size
        elif kind in ("power", "load"):
            self._sp = float(s.setpoint if setpoint is None else setpoint)
        fixed = u_prev.copy()
        fixed[1] = lo                        # the planned share when it is not moved
        return {"u_prev": u_prev, "share_lo": lo, "share_hi": hi, "fixed": fixed,
                "bias": np.zeros(3) if bias is None else np.asarray(bias, dtype=float),
                "d": float(d_hat)}

    def step(self, x_hat, d_hat: float, u_prev, *, share_bounds=None, bias=None,
             setpoint=None, warm: bool = True, raise_on_failure: bool = True) -> MPCStep:
        """The MPC move from the estimated state: the arguments and the result as
        :meth:`ocp.mpc.FeedRateMPC.step`; ``iterations`` counts SQP iterations (QPs)."""
        x_hat = self._checked_state(x_hat)
        ctx = self._context(u_prev, share_bounds, bias, setpoint, d_hat)
        self._qp_times = []
        t0 = time.perf_counter()
        V, W = self._initial_moves(ctx, warm)
        try:
            V, pred, n_lin = self._start(V, W, x_hat, d_hat, ctx)
        except SolverError as exc:
            self._warm = None
            if raise_on_failure:
                raise
            return self._failed(ctx["u_prev"], ctx["share_lo"], exc, time.perf_counter() - t0)
        phi, _ = self._merit(pred, V, ctx)
        run = SQPRun(x_hat, d_hat, ctx, t0, V, pred, phi, watchdog=self.options.watchdog)
        run.n_linear = n_lin
        iterate(self, run)
        return self._finish(run, raise_on_failure)

    def _checked_state(self, x_hat) -> np.ndarray:
        """The estimated state clipped at zero, checked to hold nx finite values."""
        x_hat = np.maximum(np.asarray(x_hat, dtype=float), 0.0)
        if x_hat.size != self.nx or not np.all(np.isfinite(x_hat)):
            raise InputError(f"x_hat must hold {self.nx} finite values")
        return x_hat

    def _cold_moves(self, ctx) -> np.ndarray:
        """Block moves that hold the moves in force over the horizon."""
        return np.concatenate([np.full(self.nb, prev / mv.scale)
                               for mv, prev in zip(self.mvs, self._previous(ctx))])

    def _shift_trajectory(self, W) -> np.ndarray:
        """A predicted trajectory (a row per substep) shifted by one sample, the last row
        repeated."""
        M = self.settings.substeps
        return np.concatenate([W[M:], np.repeat(W[-1:], M, axis=0)])

    def _initial_moves(self, ctx, warm: bool):
        """(V, W): the first iterate, projected on the limits - the last solution shifted by
        a sample (W its shifted trajectory) or, cold, the moves in force (W None)."""
        if warm and self._warm is not None:
            V, W = self._warm[:2]
            V = self._shift(V)
            W = self._shift_trajectory(W)
        else:
            V, W = self._cold_moves(ctx), None
        return self._project(V, ctx), W

    def _predict(self, V, x_hat, d_hat, ctx, guess, reuse=None, shift=0,
                 carry=False) -> Prediction:
        """The prediction of block moves V from x_hat (Newton from the guess trajectory,
        with the step LUs of the prediction ``reuse`` where ``jacobian_reuse`` allows)."""
        plan = self._plan(V, ctx)
        plan[:, 1] += d_hat                 # the model's share: planned + disturbance
        tol = self.options.jacobian_reuse
        return self.predictor.run(x_hat, None, None, guess=guess, plan=plan,
                                  reuse=reuse if tol is not None else None, reuse_shift=shift,
                                  reuse_tol=tol or 0.0, carry=carry)

    def _trial(self, run, Vt, base, Vb, mu, grad_l0, base_v=None):
        """(prediction, merit) at Vt, Newton from base's first-order guess about Vb; (None,
        inf) if Newton fails.  Updates run.Hv by the secant pair of the Lagrangian
        (multipliers mu) between the QP's point (``base_v``, default Vb) and Vt."""
        ctx = run.ctx
        try:
            pt = self._predict(Vt, run.x_hat, run.d_hat, ctx,
                               base.guess_at(self._per_sample_delta(Vt, Vb, ctx)), base)
            run.n_pred += 1
            phit = self._merit(pt, Vt, ctx)[0]
        except SolverError:
            return None, np.inf
        if run.Hv is not None and mu is not None and np.isfinite(phit):
            dt = self._qp_data(Vt, pt, ctx)
            run.Hv = _damped_bfgs(run.Hv, Vt - (Vb if base_v is None else base_v),
                                  dt["grad_f"] + dt["Jc"].T @ mu - grad_l0)
        return pt, phit

    def _is_small(self, dV) -> bool:
        """No block move changes by more than its tolerance (feed t/h, else share)."""
        o = self.options
        return all(np.max(np.abs(dV[self._block(i)])) * mv.scale
                   <= (o.tol_feed_tph if mv.name == "feed_rate" else o.tol_share)
                   for i, mv in enumerate(self.mvs))

    # ------------------------------------------------------- the SQP driver's hooks
    def qp_step(self, run) -> _QPStep:
        """The QP linearised at the iterate, solved (run.Hv starts as the objective's
        Hessian of the moves with BFGS)."""
        V = run.V
        data = self._qp_data(V, run.pred, run.ctx)
        if run.Hv is None and self.options.hessian == "bfgs":
            run.Hv = data["H"][:self.nV, :self.nV].copy()
        q, model, mu = self._qp_solve(data, run.ctx, run.Hv)
        dV = q[:self.nV] - V
        return _QPStep(data, q, mu, dV, run.phi - model, self._is_small(dV))

    def real_time_step(self, run, qs: _QPStep):
        """The real-time iteration's move: the QP's, linearised at the shifted solution."""
        run.lin_point, run.V = run.V, qs.q[:self.nV]

    def _refresh(self, run, qs: _QPStep) -> _QPStep:
        """A converged QP redone at the iterate's prediction with Jacobians at the steps'
        solutions when its sensitivities came from a reused Jacobian farther than
        ``final_jacobian_tol`` (CondensedOptions); else qs."""
        tol = self.options.final_jacobian_tol
        if tol is None or run.pred.lu_distance <= tol:
            return qs
        plan = self._plan(run.V, run.ctx)
        plan[:, 1] += run.d_hat
        # the guess is the solution: no Newton iteration, a Jacobian and LU per step
        run.pred = self.predictor.run(run.x_hat, None, None, guess=run.pred.w, plan=plan)
        run.n_pred += 1
        run.n_refreshed += 1
        return self.qp_step(run)

    def confirm(self, run, qs: _QPStep) -> _QPStep:
        """A converged QP confirmed: first with exact sensitivities (:meth:`_refresh`), then,
        a quasi-Newton QP, with the objective's own Hessian: that QP's step if it is not
        converged too (run.Hv is then restarted), else qs."""
        qs = self._refresh(run, qs)
        if not done(self.options, qs.decrease, qs.small):
            return qs
        # a quasi-Newton matrix that overestimates the curvature makes short steps with small
        # predicted decreases far from a stationary point (seen on LKAB)
        if run.Hv is None:
            return qs
        data = qs.data
        q0, model0, mu0 = self._qp_solve(data, run.ctx, None)
        dV0 = q0[:self.nV] - run.V
        if done(self.options, run.phi - model0, self._is_small(dV0)):
            return qs
        run.Hv = data["H"][:self.nV, :self.nV].copy()
        run.n_restarts += 1
        return _QPStep(data, q0, mu0, dV0, run.phi - model0, self._is_small(dV0))

    def full_trial(self, run, qs: _QPStep):
        """(V, prediction, merit) of the QP's full step (BFGS-updated by its secant pair)."""
        qs.grad_l0 = qs.data["grad_f"] + qs.data["Jc"].T @ qs.mu
        Vt = run.V + qs.dV
        pt, phit = self._trial(run, Vt, run.pred, run.V, qs.mu, qs.grad_l0)
        return Vt, pt, phit

    def line_trial(self, run, qs: _QPStep, a: float):
        """(V, prediction, merit) of the step shortened to a (no BFGS update)."""
        Vt = run.V + a * qs.dV
        pt, phit = self._trial(run, Vt, run.pred, run.V, None, None)
        return Vt, pt, phit

    def correction(self, run, qs: _QPStep, Vt, pt):
        """Second-order correction (Nocedal and Wright 2006, 18.3) of a rejected full step
        to Vt: restore the active rows at the step's true constraint values."""
        c_t, _ = self._violations(pt, Vt, run.ctx, False)
        Vs = self._correction(qs.data, qs.q, c_t, run.ctx)
        run.n_soc += 1
        ps, phis = self._trial(run, Vs, pt, Vt, qs.mu, qs.grad_l0, base_v=run.V)
        return Vs, ps, phis

    def _finish(self, run, raise_on_failure: bool) -> MPCStep:
        """The step's result at the final iterate (a relaxed step left unconfirmed undone),
        kept as the next warm start when it is applied; SolverError on a step not applied
        if raise_on_failure."""
        out = outcome(self, run, "condensed MPC")
        if not out.applied:
            self._warm = None
            if raise_on_failure:
                raise SolverError(_not_applied_message("condensed MPC", out), run.status,
                                  {"iterations": run.it, "outcome": out.status})
        else:
            self._warm = (run.V.copy(), run.pred.w.copy(), run.pred)
        step = self._result(run.V, run.pred, run.ctx, run.status, out.applied, run.it,
                            out.solve_time_s, run.phi, n_pred=run.n_pred, n_soc=run.n_soc,
                            n_relaxed=run.n_relaxed, n_restarts=run.n_restarts,
                            trial_steps=run.trial_steps, lin_point=run.lin_point,
                            n_refreshed=run.n_refreshed, n_linear=run.n_linear)
        step.outcome = out
        return step

    def _result(self, V, pred, ctx, status, success, it, solve_s, phi, **extra) -> MPCStep:
        s, N = self.settings, self.settings.intervals
        plan = self._plan(V, ctx)
        feed, share = plan[:, 0], plan[:, 1]
        Y = pred.y
        if extra.get("lin_point") is not None:
            # real-time iteration: the moves are the QP's, the outputs linearised about the
            # prediction the QP came from (no extra simulation)
            Y = Y + np.einsum("kon,n->ko", pred.dy,
                              self._per_sample_delta(V, extra["lin_point"], ctx))
        c, _ = self._violations(Prediction(Y, None, pred.w, None, 0, 0, 0.0), V, ctx, False)
        e = np.maximum(c, 0.0)                      # slacks, slack units
        slack = dict.fromkeys(self.slack_keys, 0.0)
        slack_max = dict.fromkeys(self.slack_keys, 0.0)
        for r, row in enumerate(self.rows):
            key, unit = row_key(row), self._row_unit[r]
            if row[1] == 0:
                slack[key] = float(e[r] * unit)
            slack_max[key] = max(slack_max[key], float(e[r] * unit))
        soft = bool(np.any(e > 1e-4))
        t_pred = s.sample_h * np.arange(1, N + 1)
        predicted = {"t_h": t_pred.tolist(), "feed_tph": feed.tolist(), "share": share.tolist(),
                     "filling": Y[:, 0].tolist(), "power_kw": Y[:, 1].tolist(),
                     "passing": Y[:, 2].tolist(), "product_tph": Y[:, 3].tolist(),
                     "holdup_t": Y[:, 4].tolist(), "speed": plan[:, 2].tolist(),
                     "water": plan[:, 3].tolist()}
        if s.objective_kind == "p80":
            predicted["passing_at_setpoint"] = Y[:, 5].tolist()
        for name in s.mill_limits:       # another mill of a circuit (held by the MPC)
            outs = self.predictor.outputs
            predicted[f"power_{name}_kw"] = Y[:, outs.index(f"power_kw:{name}")].tolist()
            predicted[f"filling_{name}"] = Y[:, outs.index(f"filling:{name}")].tolist()
        step = MPCStep(feed_tph=float(feed[0]), share=float(share[0]), status=status,
                       success=success, iterations=int(it), solve_s=solve_s,
                       objective=float(phi), slack=slack, slack_max=slack_max,
                       soft_violation=soft, predicted=predicted,
                       moves=dict(zip(MV_NAMES, (float(v) for v in plan[0]))))
        self.last_info = {"qp_s": list(self._qp_times), "predictions": extra.get("n_pred"),
                          "trial_steps": extra.get("trial_steps"),
                          "second_order_corrections": extra.get("n_soc"),
                          "relaxed_steps": extra.get("n_relaxed"),
                          "bfgs_restarts": extra.get("n_restarts"),
                          "newton_iterations": pred.newton_iterations,
                          "max_residual": pred.max_residual,
                          "jacobians_reused": extra.get("n_reused"),
                          "sensitivity_refreshes": extra.get("n_refreshed"),
                          "linear_start_qps": extra.get("n_linear"),
                          "lu_distance": pred.lu_distance}
        return step

    def _failed(self, u_prev, share_lo, exc, solve_s) -> MPCStep:
        """The step of a failed prediction (raise_on_failure=False): hold the last move
        (outcome ``solver_failed``, not applied)."""
        N = self.settings.intervals
        nan = [float("nan")] * N
        self.last_info = {"error": str(exc)}
        held = dict(zip(MV_NAMES, (float(v) for v in u_prev)))
        held["share"] = float(share_lo)
        out = StepOutcome("solver_failed", 0, float(solve_s), False,
                          f"the prediction of the mill's hold-ups failed: {exc}")
        return MPCStep(outcome=out, feed_tph=float(u_prev[0]), share=float(share_lo), moves=held,
                       status=str(getattr(exc, "status", "") or "prediction_failed"),
                       success=False, iterations=0, solve_s=solve_s, objective=float("nan"),
                       slack=dict.fromkeys(self.slack_keys, float("nan")),
                       slack_max=dict.fromkeys(self.slack_keys, float("nan")),
                       soft_violation=False,
                       predicted={"t_h": (self.settings.sample_h * np.arange(1, N + 1)).tolist(),
                                  **{k: nan for k in ("feed_tph", "share", "filling",
                                                      "power_kw", "passing", "product_tph",
                                                      "holdup_t")}})

    def _per_sample_delta(self, V, V0, ctx):
        """The change of the per-sample moves (sample-major, as the columns of
        Prediction.dy) between block moves V0 and V."""
        cols = [mv.column for mv in self.mvs]
        return (self._plan(V, ctx) - self._plan(V0, ctx))[:, cols].ravel()

    def reset(self):
        """Forget the warm start (the next solve starts cold)."""
        self._warm = None

    def describe(self) -> dict:
        """Problem size and solver settings (for reports and benchmarks)."""
        s = self.settings
        return {"states": self.nx, "lifted": self.nz, "intervals": s.intervals,
                "substeps": s.substeps, "sample_min": s.sample_min, "horizon_min": s.horizon_min,
                "nlp_variables": self.nq, "nlp_constraints": self.n_rows,
                "transcription": "condensed single shooting, implicit Euler (Newton, sparse "
                                 "LU, forward sensitivities), SQP (objective Hessian"
                                 + (" + damped BFGS" if self.options.hessian == "bfgs" else "")
                                 + ", dense QP)",
                "objective": s.objective_kind, "blend_control": s.blend_control,
                "manipulated": list(s.manipulated), "blocking": list(self.blocks),
                "build_s": self.build_s, "qp_solver": self.qp_solver_name,
                "options": asdict(self.options), "ipopt_options": {}}


__all__ = ["MILL_ROWS", "OUTPUTS", "QP_SOLVER_OPTIONS", "SLACK_UNIT", "CondensedMPC", "CondensedOptions",
           "HorizonPredictor", "Prediction"]
