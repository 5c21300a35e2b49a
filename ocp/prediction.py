"""The condensed controller's horizon prediction: implicit-Euler steps of the lifted DAE
solved by Newton's method, with forward sensitivities in the moves.

A move plan gives, per sample, the four inputs the controller may move
(:data:`ocp.controls.MV_NAMES`): feed rate (t/h), the model's share of one component (the
planned share plus the estimated disturbance), mill speed (fraction of critical) and feed water
(t per t of ore).  The prediction differentiates in the manipulated ones only
(``mv_columns``); the others enter as constants.  See :mod:`ocp.condensed` for the method and
its measured cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from estimation.implicit_euler import (NEWTON_REFRESH_RATIO, Evaluator,  # noqa: F401
                                       ImplicitEulerStep)
from estimation.inputs import model_inputs
from gtmms_casadi.errors import InputError
from gtmms_casadi.mill import MillModel

#: Outputs of the prediction, per sample (columns of Prediction.y): "passing" is the product
#: passing at the spec size, "passing_target" at the P80 set-point's size (= "passing" when
#: no P80 is tracked).
OUTPUTS = ("filling", "power_kw", "passing", "product_tph", "holdup_t", "passing_target")
#: Columns of a move plan (:data:`ocp.controls.MV_NAMES`).
PLAN_COLUMNS = 4


@dataclass
class Prediction:
    """A horizon simulation: y (N, 6 + 2 per extra mill) outputs at the end of each sample
    (:attr:`HorizonPredictor.outputs`: :data:`OUTPUTS`, then each extra mill's power and filling),
    dy (N, 5, N*nv) their derivatives in the per-sample moves (column k*nv + i: move i of
    sample k, i = 0 feed t/h, 1 share), w (N*substeps, nx+nz) the scaled step solutions,
    dw (N*substeps, nx+nz, N*nv) their derivatives in the moves, and Newton's statistics."""

    y: np.ndarray
    dy: np.ndarray | None
    w: np.ndarray
    dw: np.ndarray | None
    newton_iterations: int
    jacobians: int
    max_residual: float
    #: Newton iterates the projection onto w >= 0 moved (estimation.implicit_euler): 0 when
    #: every step's Newton stayed among non-negative hold-ups by itself
    projections: int = 0
    #: per step its :class:`estimation.implicit_euler.NewtonStep` (the LU a later prediction
    #: may reuse, :meth:`HorizonPredictor.run`'s ``reuse``); steps that reused one
    steps: list | None = None
    reused: int = 0

    @property
    def lu_distance(self) -> float:
        """The largest max |w - w_lu| over the steps: how far from its step's solution the LU
        of the sensitivities was evaluated (scaled unknowns; 0: every one at its solution)."""
        return max((st.lu_distance for st in self.steps), default=0.0) if self.steps else 0.0

    def guess_at(self, delta) -> np.ndarray:
        """First-order prediction of w at per-sample moves changed by ``delta`` (N*nv,
        ordered as the columns of dy): a Newton start whose error is O(|delta|^2)."""
        if self.dw is None:
            return self.w
        return self.w + self.dw @ np.asarray(delta, dtype=float)


def _inputs_with_defaults(m: MillModel, u):
    """u with the input blocks a move plan does not set (a circuit's other mills' speeds,
    ``unit_speed``, fraction of critical) at their layout defaults, as the plant's numeric
    inputs have them: estimation.inputs.model_inputs leaves them at zero in its symbolic
    branch (a ball mill at speed 0 draws no power in the prediction)."""
    L = m.layout.inputs
    for name, value in L.defaults.items():
        if name not in ("feed_rate", "blend", "water", "speed"):
            u[L.slice(name)] = ca.DM(np.asarray(value, dtype=float).ravel())
    return u


def _mill_outputs(m: MillModel, out: dict, names) -> list:
    """Net power (kW) and filling (-) of each named mill of a circuit (its index in
    ``m.mill_names``; the circuit's outputs ``mill_power_kw``, ``mill_filling``)."""
    names = tuple(names)
    if not names:
        return []
    mills = list(getattr(m, "mill_names", None) or [])
    if not mills or "mill_power_kw" not in out:
        raise InputError(f"extra_outputs {list(names)}: the model is not a circuit with "
                         f"several mills")
    extra = []
    for name in names:
        if name not in mills:
            raise InputError(f"extra_outputs: {name!r} is not a mill of the circuit "
                             f"{mills}")
        j = mills.index(name)
        extra += [out["mill_power_kw"][j], out["mill_filling"][j]]
    return extra


class HorizonPredictor:
    """Implicit-Euler horizon simulation of the lifted DAE with forward sensitivities in the
    moves (see the module docstring).  Built once per controller; :meth:`run` per call.

    Moves are given per sample as feed (t/h), model share (planned share + disturbance),
    and optionally speed and water (default: ``speed``, ``water_ratio``).  ``mv_columns``:
    the plan columns (0 feed, 1 share, 2 speed, 3 water) to differentiate in; default the
    first ``nv`` (1: the feed only, 2: feed and share).  ``target_size_mm``: the size of the
    "passing_target" output (a tracked P80; default the spec size).  ``jit``: the step's
    residual and Jacobian compiled by gcc (:class:`~estimation.implicit_euler.
    ImplicitEulerStep`).
    """

    def __init__(self, model: MillModel, p, x_scale, z_scale, *, sample_h: float,
                 substeps: int, intervals: int, component: str, water_ratio: float,
                 speed: float, product_size_mm, product_component=None, nv: int = 1,
                 mv_columns=None, target_size_mm=None, extra_outputs=(),
                 newton_tol: float = 1e-9, newton_max_iter: int = 40,
                 exact_sensitivities: bool = False, jit: bool = False):
        self.model = m = model
        L = m.layout
        self.nx, self.nz = nx, nz = L.state.size, L.lifted.size
        self.nw = nx + nz
        self.mv_columns = cols = (tuple(range(nv)) if mv_columns is None
                                  else tuple(int(c) for c in mv_columns))
        self.N, self.M, self.nv = intervals, substeps, len(cols)
        self.h = h = sample_h / substeps
        self.p = np.asarray(p, dtype=float)
        self.xsc = np.asarray(x_scale, dtype=float)
        self.zsc = np.asarray(z_scale, dtype=float)
        self.component = component
        self.water_ratio, self.speed = water_ratio, speed
        self.newton_tol, self.newton_max_iter = newton_tol, newton_max_iter
        self.exact_sensitivities = exact_sensitivities
        # the implicit-Euler step and its Newton: the core shared with the MHE (one rule for
        # non-negative hold-ups, estimation.implicit_euler)
        self.core = core = ImplicitEulerStep(
            m, self.p, lambda v: _inputs_with_defaults(m, model_inputs(
                m, v[0], v[1], component, water_ratio=v[3], speed=v[2])),
            PLAN_COLUMNS, self.xsc, self.zsc, h, newton_tol=newton_tol,
            newton_max_iter=newton_max_iter, who="condensed MPC", name="cmpc", jit=jit)
        self.jac_sparsity = core.jac_sparsity
        self._jacobian_sx = core.jacobian_function
        w, v, X, Z, u = core.w, core.v, core.X, core.Z, core.u
        # outputs at a step solution
        out = m.outputs(x=X, u=u, p=self.p)
        power, filling = m.lifted_power_and_filling(Z)
        row = (len(m.components) if product_component is None
               else L.component_index(product_component))
        product = out["passing"][row, :].T
        passing = (m.passing_at(product, product_size_mm) if product_size_mm is not None
                   else ca.SX(1.0))
        target = (m.passing_at(product, target_size_mm) if target_size_mm is not None
                  else passing)
        extra = _mill_outputs(m, out, extra_outputs)
        y = ca.vertcat(filling, power, passing, ca.sum1(ca.sum2(out["product_tph"])),
                       ca.sum1(ca.sum2(out["holdup_t"])), target, *extra)
        #: the columns of y: OUTPUTS, then each extra mill's power and filling
        self.outputs = OUTPUTS + tuple(f"{kind}:{name}" for name in extra_outputs
                                       for kind in ("power_kw", "filling"))
        self._y = Evaluator(ca.Function("cmpc_outputs", [w, v],
                                        [y, ca.densify(ca.jacobian(y, w)),
                                         ca.densify(ca.jacobian(y, v))]))
        self.stats = core.stats

    # -------------------------------------------------------------- one implicit step
    def solve_step(self, w0, xp, v, lu0=None):
        """Newton on G(w; xp, v) = 0 from w0 (:meth:`ImplicitEulerStep.solve`: iterates
        projected onto w >= 0; ``lu0`` a step whose LU starts it): the
        :class:`~estimation.implicit_euler.NewtonStep`, its LU the factorised dG/dw at the last
        Jacobian point (within a Newton step of w; at w with ``exact_sensitivities``)."""
        st = self.core.solve(w0, xp, v, lu0)
        if self.exact_sensitivities and not st.at_solution:
            st.lu, _ = self.core.jacobian(st.w, xp, v)
            st.w_lu, st.v_lu, st.at_solution = st.w, np.array(v, dtype=float), True
            st.jacobians += 1
        return st

    def _start(self, i, guess, w_prev, xp, v, reuse, shift, tol, carry=False):
        """(w0, lu0) of step i: the guess's row (else the previous step's solution, else the
        state held), and the LU of step i + shift of the prediction ``reuse`` if
        :meth:`~estimation.implicit_euler.ImplicitEulerStep.reusable` there (the last step's
        LU for rows shifted past the horizon)."""
        cand = (reuse.steps[min(i + shift, len(reuse.steps) - 1)]
                if reuse is not None and reuse.steps else None)
        if guess is not None:
            w0 = guess[i]
        elif w_prev is not None:
            w0 = w_prev
        else:
            w0 = self.initial_w(xp, v)
        lu0 = cand if cand is not None and self.core.reusable(cand, w0, v, tol) else None
        if carry and guess is not None and i > 0:
            # the correction Newton made to the previous step's guess, carried over: the
            # guess's error (at a new sample, the state estimate's correction) persists
            # over a step in the slow hold-ups
            w0 = np.maximum(w0 + (w_prev - guess[i - 1]), 0.0)
        return w0, lu0

    # -------------------------------------------------------------- the horizon
    def initial_w(self, x0s, v0) -> np.ndarray:
        return self.core.initial_w(x0s, v0)

    def plan(self, feed, share, speed=None, water=None) -> np.ndarray:
        """The (N, 4) move plan of per-sample (or constant) feed, model share, speed and
        water (default: the predictor's speed and water ratio)."""
        N = self.N
        cols = [feed, share, self.speed if speed is None else speed,
                self.water_ratio if water is None else water]
        return np.column_stack([np.broadcast_to(np.asarray(c, dtype=float), (N,))
                                for c in cols])

    def run(self, x0, feed, share, guess=None, sensitivities: bool = True, *, speed=None,
            water=None, plan=None, reuse: Prediction | None = None, reuse_shift: int = 0,
            reuse_tol: float = 0.0, carry: bool = False) -> Prediction:
        """Simulate from x0 (t, unscaled) at per-sample feed (t/h), model share, speed and
        water (or a ``plan`` from :meth:`plan`); guess: (N*substeps, nw) scaled step
        solutions to start Newton from (e.g. a previous run's ``w``), default the previous
        step's solution.  reuse: an earlier prediction whose step LUs start Newton where
        they are within ``reuse_tol`` (:meth:`_start`; its step i + ``reuse_shift`` for step
        i: ``substeps`` when it is the previous sample's); None: a Jacobian at every step's
        guess.  carry: start each step from its guess row plus the correction Newton made to
        the previous row (a guess that is the previous sample's trajectory, shifted).  Each
        step keeps its previous state, inputs and dG/dv (:class:`~estimation.implicit_euler.
        NewtonStep`, for :meth:`linearised`)."""
        N, M, nv, nx, nw = self.N, self.M, self.nv, self.nx, self.nw
        xp = np.asarray(x0, dtype=float) / self.xsc
        plan = self.plan(feed, share, speed, water) if plan is None else plan
        mv = list(self.mv_columns)
        ny = len(self.outputs)
        Y = np.empty((N, ny))
        dY = np.zeros((N, ny, N * nv)) if sensitivities else None
        W = np.empty((N * M, nw))
        dW = np.zeros((N * M, nw, N * nv)) if sensitivities else None
        Sx = np.zeros((nx, N * nv))
        iters = jacs = 0
        proj0 = self.stats["projections"]
        rmax = 0.0
        w_prev = None
        steps = []
        for k in range(N):
            v = plan[k]
            cols = (k + 1) * nv
            for j in range(M):
                i = k * M + j
                w0, lu0 = self._start(i, guess, w_prev, xp, v, reuse, reuse_shift, reuse_tol,
                                      carry)
                st = self.solve_step(w0, xp, v, lu0)
                st.xp, st.v = xp, np.array(v, dtype=float)
                steps.append(st)
                w, lu = st.w, st.lu
                iters += st.iterations
                jacs += st.jacobians
                rmax = max(rmax, st.residual)
                W[i] = w
                if sensitivities:
                    gv = st.gv = self.core.dG_dv(w, xp, v)
                    rhs = np.zeros((nw, cols))
                    rhs[:nx] = Sx[:, :cols]
                    rhs[:, k * nv:cols] -= gv[:, mv]
                    Sw = lu.solve(rhs)
                    Sx[:, :cols] = Sw[:nx]
                    dW[i, :, :cols] = Sw
                xp = w[:nx]
                w_prev = w
            y, yw, yv = self._y(w, v)
            Y[k] = y
            if sensitivities:
                yw = yw.reshape(ny, nw, order="F")
                yv = yv.reshape(ny, PLAN_COLUMNS, order="F")
                dY[k, :, :cols] = yw @ Sw
                dY[k, :, k * nv:cols] += yv[:, mv]
        return Prediction(y=Y, dy=dY, w=W, dw=dW, newton_iterations=iters, jacobians=jacs,
                          max_residual=rmax, projections=self.stats["projections"] - proj0,
                          steps=steps, reused=sum(st.reused for st in steps))

    def linearised(self, prev: Prediction, x0, plan) -> Prediction | None:
        """The prediction of ``plan`` from x0 to first order about ``prev`` (the previous
        sample's, shifted by a sample): :func:`linearised_prediction`."""
        return linearised_prediction(self, prev, x0, plan)

    def casadi_function(self, rootfinder: str = "newton") -> ca.Function:
        """The same prediction as one CasADi Function (feed[N], share[N], x0, guess) ->
        (y[6 x N], w[nw x N*M]) through ``ca.rootfinder`` with the structured Jacobian:
        differentiable by CasADi (forward sensitivities through the rootfinder's linear
        solver), used to cross-check :meth:`run` and its derivatives.  About 2x slower
        than :meth:`run` (Newton re-evaluates the 300k-instruction step Jacobian in every
        iteration and again for the sensitivities)."""
        N, M, nx, nw = self.N, self.M, self.nx, self.nw
        w, xp, v = (ca.SX.sym("w", nw), ca.SX.sym("xp", nx), ca.SX.sym("v", PLAN_COLUMNS))
        A, G = self._jacobian_sx(w, xp, v)
        res = ca.Function("cmpc_rf_residual", [w, ca.vertcat(xp, v)], [G])
        jac = ca.Function("cmpc_rf_jac", [w, ca.vertcat(xp, v)], [A, G])
        rf = ca.rootfinder("cmpc_step", rootfinder, res,
                           {"jacobian_function": jac, "linear_solver": "csparse",
                            "abstol": self.newton_tol, "line_search": False,
                            "max_iter": self.newton_max_iter, "error_on_fail": False}
                           if rootfinder == "newton" else
                           {"jacobian_function": jac, "linear_solver": "csparse",
                            "abstol": self.newton_tol, "error_on_fail": False})
        yfun = self._y.fn
        F, S = ca.MX.sym("feed", N), ca.MX.sym("share", N)
        x0 = ca.MX.sym("x0", nx)
        Wg = ca.MX.sym("guess", nw, N * M)
        xk = x0 / ca.DM(self.xsc)
        ys, ws = [], []
        for k in range(N):
            vk = ca.vertcat(F[k], S[k], self.speed, self.water_ratio)
            for j in range(M):
                wk = rf(Wg[:, k * M + j], ca.vertcat(xk, vk))
                ws.append(wk)
                xk = wk[:nx]
            ys.append(yfun(wk, vk)[0])
        return ca.Function("cmpc_prediction", [F, S, x0, Wg],
                           [ca.horzcat(*ys), ca.horzcat(*ws)],
                           ["feed", "share", "x0", "guess"], ["y", "w"])


def linearised_prediction(pr: HorizonPredictor, prev: Prediction, x0, plan) -> Prediction | None:
    """The prediction of ``plan`` from x0 (t) to first order about ``prev``, the previous
    sample's prediction shifted by a sample: no Newton, no residual.

    Each step is the step of ``prev`` it is shifted from (step i + substeps; the last
    step for the rows past its horizon) linearised to the new previous state and inputs
    (:meth:`~estimation.implicit_euler.NewtonStep.tangent`, one back-substitution with
    that step's LU), so the state estimate's and the disturbance estimate's changes
    and any change of the moves enter to first order; the outputs are evaluated at
    those steps.  The sensitivities are ``prev``'s shifted by a sample (sample k's
    response to move m is prev's of sample k + 1 to move m + 1; the last sample's
    response is taken as prev's last sample's: the same lags).  None if ``prev`` lacks
    the steps' data (a prediction without sensitivities).  Used for a first QP before
    the first prediction of a sample (:class:`ocp.condensed.CondensedOptions`
    ``linear_start``)."""
    N, M, nv, nx = pr.N, pr.M, pr.nv, pr.nx
    steps = prev.steps or []
    if prev.dy is None or prev.dw is None or len(steps) != N * M or \
            any(st.gv is None for st in steps):
        return None
    xp = np.asarray(x0, dtype=float) / pr.xsc
    W = np.empty((N * M, pr.nw))
    Y = np.empty((N, len(pr.outputs)))
    for k in range(N):
        for j in range(M):
            i = k * M + j
            W[i] = np.maximum(steps[min(i + M, N * M - 1)].tangent(xp, plan[k]), 0.0)
            xp = W[i, :nx]
        Y[k] = pr._y(W[i], plan[k])[0]
    dY = np.zeros_like(prev.dy)
    dW = np.zeros_like(prev.dw)
    dY[:N - 1, :, :(N - 1) * nv] = prev.dy[1:, :, nv:]
    dY[N - 1] = prev.dy[N - 1]
    dW[:(N - 1) * M, :, :(N - 1) * nv] = prev.dw[M:, :, nv:]
    dW[(N - 1) * M:] = prev.dw[(N - 1) * M:]
    return Prediction(y=Y, dy=dY, w=W, dw=dW, newton_iterations=0, jacobians=0,
                      max_residual=float("nan"))
