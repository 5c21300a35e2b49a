"""Robust multi-stage NMPC: a scenario tree over the hard-ore share and the ore's hardness, on
the condensed controller.

Why.  The nominal controller (:class:`ocp.condensed.CondensedMPC`) predicts with the
estimated share d_hat alone; against the estimate's error it needs hand-tuned back-offs of its
limits (``mpc_backoff_filling``, ``mpc_backoff_p80_passing``).  A multi-stage MPC (Scokaert and
Mayne 1998; Lucia, Finkler and Engell 2013) instead predicts S scenarios of the uncertain
share, d_hat + delta_s, each with its own future moves, and asks every scenario to meet every
limit; the moves of the first block are common to all (non-anticipativity: the move applied
now cannot know which scenario comes true; later moves can react, as the controller will at
the next samples).  That is the robust horizon of one block, do-mpc's default
(``n_robust = 1``).

The problem, with V_s the block moves of scenario s (:class:`CondensedMPC`'s decisions):

    minimise   sum_s w_s f_s(V_s) + sum_s sum_j [rho1 e_sj + rho2 e_sj^2]
    subject to c_sj(V_s) <= e_sj, e >= 0, the bounds and rate limits of every V_s,
               V_s[first block] = V_1[first block]                  (non-anticipativity)

solved by SQP: every iteration builds each scenario's QP data with the condensed controller's
own code (one prediction with sensitivities per scenario), stacks them block-diagonally with
the non-anticipativity rows, and solves one dense QP (qpOASES); the step is accepted on an
Armijo decrease of the summed exact-penalty merit (watchdog, backtracking: the SQP driver of
:mod:`ocp.sqp`, the nominal controller's own, so a failed QP is ``qp_failed`` and never
applied, as there).  Each scenario's Hessian
block is the objective's, plus damped BFGS updates of its constraints' curvature from the
stacked QP's multipliers, as in the nominal controller.

Cost: S predictions per iteration (S = 3: about three times the nominal step).

Hardness.  A scenario may also differ in the ore's hardness: a factor h on the 4D
normaliser E_top (kWh/t) of every component (``appearance.<c>.e_top_kwh_t``; harder ore,
larger E_top, as the sweeps' ``magnetite_hardness``).  E_top is a model parameter, fixed in
a horizon predictor when it is built, so each hardness factor has its own
:class:`ocp.prediction.HorizonPredictor` (built on first use, ~0.3 s on LKAB, and kept); the
factors are the estimate (the EKF's hardness state, else 1) times (1 + offset), rounded to
:data:`HARDNESS_GRID`.  The scenarios are every (share, hardness) offset pair ("product") or
the i-th share with the i-th hardness offset ("paired": corner scenarios, e.g. more silicate
with harder ore, both of which fill the mill).

References: Scokaert, P.O.M. and Mayne, D.Q. (1998), Min-max feedback model predictive
control for constrained linear systems, IEEE Trans. Automat. Control 43, 1136-1142; Lucia, S.,
Finkler, T. and Engell, S. (2013), Multi-stage nonlinear model predictive control applied to a
semi-batch polymerization reactor under uncertainty, J. Process Control 23, 1306-1319.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from estimation.inputs import HARDNESS_RANGE, hardness_parameter_index, with_hardness
from gtmms_casadi import validation as check
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.mill import MillModel

from .condensed import (
    QP_SOLVER_OPTIONS,
    CondensedMPC,
    CondensedOptions,
    _damped_bfgs,
    _not_applied_message,
)
from .mpc import MPCSettings, MPCStep
from .sqp import SQPProblem, SQPRun, iterate, outcome


@dataclass
class _StackedStep:
    """The stacked QP's step from an iterate: the new moves per scenario, the predicted merit
    decrease, whether the step is within the feed tolerance, and each scenario's QP data and
    output-row multipliers."""

    newV: list
    decrease: float
    small: bool
    datas: list
    mus: list


class MultiStageMPC(SQPProblem):
    """Multi-stage (scenario-tree) NMPC over the share disturbance and the ore's hardness;
    the interface of :class:`CondensedMPC` (``step`` -> :class:`ocp.mpc.MPCStep` of the
    nominal scenario, ``reset``, ``describe``).

    share_offsets: the share offsets from the estimate (fractions), e.g. (-0.04, 0.0, 0.04).
    hardness_offsets: relative offsets of the hardness factor (on E_top of the
        ``hardness_index`` parameters, kWh/t) about its estimate, e.g. (-0.03, 0.0, 0.03);
        default (0.0,): the tree is over the share only.
    tree: "product" (every share offset with every hardness offset) or "paired" (the i-th
        with the i-th: corner scenarios, e.g. a harder ore with more silicate).
    hardness_index: the E_top entries of p (:func:`estimation.inputs.hardness_parameter_index`;
        default every component's).
    weights: the scenarios' objective weights (default equal), summing to 1.

    The scenario (0, 0) must be among them (the nominal scenario reported).  A branch of
    hardness factor h predicts with its own parameters (p with E_top x h): one
    :class:`ocp.prediction.HorizonPredictor` per factor, built on first use (about 0.3 s on
    LKAB) and kept; the factors are the estimate (``step``'s ``hardness``, rounded to
    :data:`HARDNESS_GRID`) times (1 + offset).  With one scenario (0, 0) this is the nominal
    controller acting on a hardness estimate.
    """

    def __init__(self, model: MillModel, settings: MPCSettings | None = None, p=None,
                 reference=None, *, options: CondensedOptions | dict | None = None,
                 share_offsets=(-0.04, 0.0, 0.04), hardness_offsets=(0.0,),
                 tree: str = "product", hardness_index=None, weights=None):
        t0 = time.perf_counter()
        self.base = base = CondensedMPC(model, settings, p, reference, options=options)
        self.model, self.settings, self.options = model, base.settings, base.options
        self.p = base.p
        self.branches = _branches(share_offsets, hardness_offsets, tree)
        self.tree = tree
        self.hardness_index = (hardness_parameter_index(model, None, "hardness_index")
                               if hardness_index is None else np.asarray(hardness_index, int))
        self._predictors = {1.0: base.predictor}
        self._hardness = 1.0
        S = len(self.branches)
        w = np.full(S, 1.0 / S) if weights is None else np.asarray(weights, dtype=float)
        if w.shape != (S,) or np.any(w < 0) or abs(w.sum() - 1.0) > 1e-9:
            raise InputError(f"weights: {S} non-negative numbers summing to 1, got {weights}")
        self.offsets = np.array([b[0] for b in self.branches])
        self.hardness_offsets = np.array([b[1] for b in self.branches])
        # the tree's corners, for a tree resized each sample (spread_offsets)
        self._offset_signs = (np.sign(self.offsets), np.sign(self.hardness_offsets))
        self.weights, self.S = w, S
        self.nominal = self.branches.index((0.0, 0.0))
        nq, nV = base.nq, base.nV
        # non-anticipativity: the first block of every manipulated variable, s >= 1 vs s = 0
        first = [i * base.nb for i in range(base.nv)]
        self.na_rows = na = (S - 1) * len(first)
        NA = np.zeros((na, S * nq))
        r = 0
        for s in range(1, S):
            for j in first:
                NA[r, j], NA[r, s * nq + j] = -1.0, 1.0
                r += 1
        self.NA = NA
        self.n_rows = S * base.n_rows + na
        opts = dict(base.qp_options)
        from gtmms_casadi.quiet import silence_c_stdout

        with silence_c_stdout():
            self.qp = ca.conic("msmpc_qp", base.qp_solver_name,
                               {"h": ca.Sparsity.dense(S * nq, S * nq),
                                "a": ca.Sparsity.dense(self.n_rows, S * nq)}, opts)
        self.qp_solver_name = base.qp_solver_name
        self.nV, self.nq = nV, nq
        self._warm = None
        self.build_s = time.perf_counter() - t0

    def _predictor(self, factor: float):
        """The horizon predictor of hardness factor ``factor`` (E_top x factor), built on
        first use with the nominal predictor's settings."""
        key = round(float(factor), 6)
        pr = self._predictors.get(key)
        if pr is None:
            b = self.base
            pr = b.make_predictor(with_hardness(b.p, self.hardness_index, key))
            self._predictors[key] = pr
        return pr

    def spread_offsets(self, share_spread: float, hardness_spread: float):
        """Resize the tree from now on: every branch's share offset becomes sign(its offset
        as built) x ``share_spread`` (fraction) and its relative hardness offset sign(...) x
        ``hardness_spread``, so the tree keeps its corners and their sizes follow the
        estimate's spread (``robust_offsets_rule = "covariance"``: z standard deviations of
        the EKF's one-sample-ahead share and relative hardness).  The nominal branch stays
        (0, 0); the warm start (the scenarios' last moves) is kept."""
        check.in_range(float(share_spread), "share_spread", 0.0, 1.0)
        check.in_range(float(hardness_spread), "hardness_spread", 0.0, 0.5)
        signs = self._offset_signs
        self.offsets = signs[0] * float(share_spread)
        self.hardness_offsets = signs[1] * float(hardness_spread)

    def branch_factor(self, s: int) -> float:
        """The hardness factor branch s predicts with: the estimate x (1 + its offset)."""
        return _on_grid(self._hardness * (1.0 + self.hardness_offsets[s]))

    # ------------------------------------------------------------------ pieces
    def _predict(self, V, ctx, s, x_hat, d_hat, guess):
        plan = self.base._plan(V, ctx)
        plan[:, 1] = np.clip(plan[:, 1] + d_hat + self.offsets[s], 0.0, 1.0)
        return self._predictor(self.branch_factor(s)).run(x_hat, None, None, guess=guess,
                                                          plan=plan)

    def _merit_parts(self, pred, V, ctx):
        """(objective, penalty) of one scenario."""
        b, st = self.base, self.settings
        f = b._quadratic_objective(V, ctx) + b._output_objective(pred, V, ctx, False)[0]
        c, _ = b._violations(pred, V, ctx, False)
        e = np.maximum(c, 0.0)
        return f, st.slack_l1 * np.sum(e) + st.slack_l2 * np.sum(e ** 2)

    def _merit(self, preds, Vs, ctx):
        total = 0.0
        for s in range(self.S):
            f, pen = self._merit_parts(preds[s], Vs[s], ctx)
            total += self.weights[s] * f + pen
        return total

    def _stacked_qp(self, Vs, preds, ctx, Hvs):
        """The stacked QP's data and each scenario's (data, weight)."""
        b, S, nq, nV = self.base, self.S, self.nq, self.nV
        H = np.zeros((S * nq, S * nq))
        g = np.zeros(S * nq)
        A = np.zeros((self.n_rows, S * nq))
        lba = np.zeros(self.n_rows)
        uba = np.zeros(self.n_rows)
        lbx, ubx = np.zeros(S * nq), np.zeros(S * nq)
        datas = []
        nr = b.n_rows
        for s in range(S):
            d = b._qp_data(Vs[s], preds[s], ctx)
            datas.append(d)
            q = slice(s * nq, (s + 1) * nq)
            Hs, gs = d["H"].copy(), d["g"].copy()
            Hs[:nV, :nV] = Hvs[s] if Hvs[s] is not None else Hs[:nV, :nV]
            gs[:nV] = d["grad_f"] - Hs[:nV, :nV] @ Vs[s]
            Hs[:nV, :nV] *= self.weights[s]
            gs[:nV] *= self.weights[s]
            H[q, q], g[q] = Hs, gs
            A[s * nr:(s + 1) * nr, q] = d["A"]
            lba[s * nr:(s + 1) * nr], uba[s * nr:(s + 1) * nr] = d["lba"], d["uba"]
            lbx[q], ubx[q] = b._bounds(ctx)
        A[S * nr:] = self.NA
        return dict(H=H, g=g, A=A, lba=lba, uba=uba, lbx=lbx, ubx=ubx), datas

    def _qp_solve(self, qp, datas, Vs):
        """The stacked QP's solution: (new moves per scenario, predicted merit decrease,
        per-scenario output-row multipliers)."""
        b, S, nq, nV, nr = self.base, self.S, self.nq, self.nV, self.base.n_rows
        x0 = np.concatenate([np.concatenate([Vs[s], np.maximum(datas[s]["c0"], 0.0)])
                             for s in range(S)])
        sol = self.qp(h=qp["H"], g=qp["g"], a=qp["A"], lba=qp["lba"], uba=qp["uba"],
                      lbx=qp["lbx"], ubx=qp["ubx"], x0=x0)
        st = self.qp.stats()
        q = np.array(sol["x"].full()).ravel()
        if not (bool(st.get("success", True)) and np.all(np.isfinite(q))):
            raise SolverError(f"multi-stage MPC: the QP solver {self.qp_solver_name} failed "
                              f"({st.get('return_status', '?')})",
                              str(st.get("return_status", "qp_failed")), st)
        q = np.clip(q, qp["lbx"], qp["ubx"])
        lam = np.array(sol["lam_a"].full()).ravel()
        newV, mus, decrease = [], [], 0.0
        ss = self.settings
        for s in range(S):
            qs = q[s * nq:(s + 1) * nq]
            d, e = qs[:nV] - Vs[s], np.maximum(qs[nV:], 0.0)
            data = datas[s]
            Hs = qp["H"][s * nq:s * nq + nV, s * nq:s * nq + nV]
            f0 = b._quadratic_objective(Vs[s], ctx=self._ctx) + data["f_out"]
            e0 = np.maximum(data["c0"], 0.0)
            phi0 = self.weights[s] * f0 + ss.slack_l1 * e0.sum() + ss.slack_l2 * (e0 ** 2).sum()
            model = (self.weights[s] * (f0 + data["grad_f"] @ d) + 0.5 * d @ Hs @ d
                     + ss.slack_l1 * e.sum() + ss.slack_l2 * (e ** 2).sum())
            decrease += phi0 - model
            newV.append(qs[:nV])
            mus.append(np.maximum(lam[s * nr:(s + 1) * nr][data["row0"]:], 0.0))
        return newV, decrease, mus

    # ------------------------------------------------------------------ the step
    def step(self, x_hat, d_hat: float, u_prev, *, share_bounds=None, bias=None,
             setpoint=None, warm: bool = True, raise_on_failure: bool = True,
             hardness: float | None = None) -> MPCStep:
        """The robust move from the estimated state (arguments as :meth:`CondensedMPC.step`;
        ``hardness``: the estimated hardness factor the tree is centred on, default 1, the
        model's own); the result is the nominal scenario's plan with the moves common to
        all; its ``slack_max`` is the worst over the scenarios."""
        b = self.base
        if hardness is not None:
            check.in_range(float(hardness), "hardness", *HARDNESS_RANGE)
            self._hardness = float(hardness)
        x_hat = b._checked_state(x_hat)
        ctx = self._ctx = b._context(u_prev, share_bounds, bias, setpoint, d_hat)
        b._qp_times = []
        t0 = time.perf_counter()
        Vs, Ws = self._initial_moves(ctx, warm)
        try:
            preds = self._first_predictions(Vs, Ws, ctx, x_hat, d_hat)
        except SolverError as exc:
            self._warm = None
            if raise_on_failure:
                raise
            return b._failed(ctx["u_prev"], ctx["share_lo"], exc, time.perf_counter() - t0)
        run = SQPRun(x_hat, d_hat, ctx, t0, Vs, preds, self._merit(preds, Vs, ctx),
                     watchdog=self.options.watchdog, Hv=[None] * self.S)
        iterate(self, run)
        return self._finish(run, raise_on_failure)

    def _initial_moves(self, ctx, warm: bool):
        """(Vs, Ws) per scenario, projected on the limits: the last solutions shifted by a
        sample (Ws their shifted trajectories) or, cold, the moves in force (Ws None)."""
        b, S = self.base, self.S
        if warm and self._warm is not None:
            Vs = [b._shift(V) for V in self._warm[0]]
            Ws = [b._shift_trajectory(W) for W in self._warm[1]]
        else:
            V0 = b._cold_moves(ctx)
            Vs, Ws = [V0.copy() for _ in range(S)], [None] * S
        return [b._project(V, ctx) for V in Vs], Ws

    def _first_predictions(self, Vs, Ws, ctx, x_hat, d_hat) -> list:
        """The scenarios' predictions at the first iterate, from the warm trajectories Ws or,
        if Newton fails from them, afresh."""
        S = self.S
        try:
            return [self._predict(Vs[s], ctx, s, x_hat, d_hat, Ws[s]) for s in range(S)]
        except SolverError:
            return [self._predict(Vs[s], ctx, s, x_hat, d_hat, None) for s in range(S)]

    def _trial(self, run, Vt, Vb, base):
        """(predictions, merit) at Vt, Newton from base's first-order guesses about Vb;
        (None, inf) if Newton fails in any scenario."""
        b, ctx = self.base, run.ctx
        try:
            pt = [self._predict(Vt[s], ctx, s, run.x_hat, run.d_hat, base[s].guess_at(
                b._per_sample_delta(Vt[s], Vb[s], ctx))) for s in range(self.S)]
            return pt, self._merit(pt, Vt, ctx)
        except SolverError:
            return None, np.inf

    def _update_bfgs(self, run, Vt, pt, qs: _StackedStep):
        """Damped BFGS updates of each scenario's block of run.Hv by the secant pair of its
        Lagrangian (the stacked QP's multipliers) from the iterate to Vt (predictions pt)."""
        if self.options.hessian != "bfgs":
            return
        b, Vb = self.base, run.V
        for s in range(self.S):
            dt = b._qp_data(Vt[s], pt[s], run.ctx)
            # the block is scaled by w_s in the stacked QP, whose multipliers are
            # those of w_s f_s + mu_s c_s
            mu = qs.mus[s] / max(self.weights[s], 1e-12)
            y = (dt["grad_f"] + dt["Jc"].T @ mu - qs.datas[s]["grad_f"]
                 - qs.datas[s]["Jc"].T @ mu)
            run.Hv[s] = _damped_bfgs(run.Hv[s], Vt[s] - Vb[s], y)

    # ------------------------------------------------------- the SQP driver's hooks
    def time_limit(self) -> float | None:
        """The deadline of a step: time_limit_s per scenario (None: none)."""
        t = self.options.time_limit_s
        return None if t is None else t * self.S

    def qp_step(self, run) -> _StackedStep:
        """The stacked QP linearised at the iterate, solved (run.Hv start as the scenarios'
        objective Hessians of the moves with BFGS)."""
        o = self.options
        qp, datas = self._stacked_qp(run.V, run.pred, run.ctx, run.Hv)
        if run.Hv[0] is None and o.hessian == "bfgs":
            run.Hv = [d["H"][:self.nV, :self.nV].copy() for d in datas]
        newV, decrease, mus = self._qp_solve(qp, datas, run.V)
        small = all(np.max(np.abs(nv - V)) * self.settings.feed_max_tph
                    <= o.tol_feed_tph for nv, V in zip(newV, run.V))
        return _StackedStep(newV, decrease, small, datas, mus)

    def real_time_step(self, run, qs):
        raise InputError("the multi-stage controller has no real-time-iteration mode")

    def full_trial(self, run, qs: _StackedStep):
        Vt = qs.newV
        pt, phit = self._trial(run, Vt, run.V, run.pred)
        return Vt, pt, phit

    def line_trial(self, run, qs: _StackedStep, a: float):
        Vt = [V + a * (nv - V) for V, nv in zip(run.V, qs.newV)]
        pt, phit = self._trial(run, Vt, run.V, run.pred)
        return Vt, pt, phit

    def before_accept(self, run, qs: _StackedStep, Vt, pt):
        """The scenarios' BFGS blocks updated by the accepted step's secant pairs."""
        self._update_bfgs(run, Vt, pt, qs)

    def _finish(self, run, raise_on_failure: bool) -> MPCStep:
        """The step's result at the final iterate (a relaxed step left unconfirmed undone),
        kept as the next warm start when it is applied; SolverError on a step not applied
        (a QP failure among them) if raise_on_failure."""
        out = outcome(self, run, "multi-stage MPC")
        if not out.applied:
            self._warm = None
            if raise_on_failure:
                raise SolverError(_not_applied_message("multi-stage MPC", out), run.status,
                                  {"iterations": run.it, "outcome": out.status})
        else:
            self._warm = ([V.copy() for V in run.V], [pr.w.copy() for pr in run.pred])
        res = self._robust_result(run, out.applied, out.solve_time_s)
        res.outcome = out
        return res

    def _robust_result(self, run, success: bool, solve_s: float) -> MPCStep:
        """The nominal scenario's result with the worst slacks over the scenarios and each
        scenario's predicted filling, passing and feed (t/h)."""
        b, S, ctx, Vs, preds = self.base, self.S, run.ctx, run.V, run.pred
        k = self.nominal
        res = b._result(Vs[k], preds[k], ctx, run.status, success, run.it, solve_s, run.phi)
        for s in range(S):
            other = b._result(Vs[s], preds[s], ctx, run.status, success, run.it, solve_s,
                              run.phi)
            res.slack_max = {key: max(res.slack_max[key], other.slack_max[key])
                             for key in res.slack_max}
            res.soft_violation = res.soft_violation or other.soft_violation
        res.predicted["scenarios"] = {
            f"share {self.offsets[s]:+.3f}, hardness x{self.branch_factor(s):.3f}": {
                "filling": preds[s].y[:, 0].tolist(),
                "passing": preds[s].y[:, 2].tolist(),
                "feed_tph": b._plan(Vs[s], ctx)[:, 0].tolist()}
            for s in range(S)}
        return res

    def reset(self):
        self._warm = None
        self.base.reset()

    def describe(self) -> dict:
        d = self.base.describe()
        over = ("the share and the hardness" if np.any(self.hardness_offsets != 0)
                else "the share")
        what = (f"multi-stage (scenario tree over {over}, robust horizon one block)"
                if self.S > 1 else "one scenario, on the hardness estimate")
        d.update({"transcription": f"{what} on " + d["transcription"],
                  "scenarios": {"share_offsets": self.offsets.tolist(),
                                "hardness_offsets": self.hardness_offsets.tolist(),
                                "tree": self.tree, "weights": self.weights.tolist()},
                  "nlp_variables": self.S * self.nq, "nlp_constraints": self.n_rows,
                  "build_s": self.build_s})
        return d


#: Hardness estimates are rounded to this grid before a branch's predictor is chosen (a
#: predictor per factor is built once; 0.005 is well inside the estimate's noise).
HARDNESS_GRID = 0.005


def _on_grid(h: float) -> float:
    return round(round(float(h) / HARDNESS_GRID) * HARDNESS_GRID, 6)


def _branches(share_offsets, hardness_offsets, tree: str) -> list:
    """The scenarios (share offset, relative hardness offset): every pair ("product") or the
    i-th with the i-th ("paired"); (0, 0) among them, all distinct."""
    so = [float(v) for v in share_offsets]
    ho = [float(v) for v in (hardness_offsets if hardness_offsets is not None else (0.0,))]
    for v in so:
        check.in_range(v, "share_offsets", -1.0, 1.0)
    for v in ho:
        check.in_range(v, "hardness_offsets", -0.5, 0.5)
    if tree == "product":
        br = [(a, b) for a in so for b in ho]
    elif tree == "paired":
        if len(so) != len(ho):
            raise InputError(f"tree 'paired': as many share offsets {so} as hardness "
                             f"offsets {ho}")
        br = list(zip(so, ho))
    else:
        raise InputError(f"tree must be 'product' or 'paired', got {tree!r}")
    if (0.0, 0.0) not in br or len(set(br)) != len(br):
        raise InputError(f"share_offsets {so}, hardness_offsets {ho}: the scenarios {br} "
                         f"must be distinct and include (0, 0) (the nominal scenario)")
    return br


__all__ = ["HARDNESS_GRID", "QP_SOLVER_OPTIONS", "MultiStageMPC"]
