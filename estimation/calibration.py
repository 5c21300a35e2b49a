"""Calibration of model parameters to a survey: weighted least squares in one IPOPT NLP.

The problem (GitHub issue 4, item 2).  Choose parameters theta by name (config key paths,
e.g. ``transport.silicate.bypass``); find

    min_{x, z, theta}  0.5 * sum_j ((y_j(x, theta) - y_j^meas) / sigma_j)^2
    s.t.  xdot(x, z, u, theta) = 0,  z - aggregates(x, u, theta) = 0,     (the steady state)
          x >= 0, z >= 0, solids volume <= its value at MAX_FILLING,
          theta_lo <= theta <= theta_hi,

with u the survey's inputs (feed rate, blend, water, speed; the config's where the survey
is silent).  Several surveys (:meth:`Calibration.fit_many`, ``gtmms fit CONFIG S1.csv
S2.csv ...``): one steady-state block (x_s, z_s) per survey at its own inputs u_s (and, with
each survey's measured feed, its own model), theta shared, the objective the sum of the
surveys' and the statistics those of the stacked residuals (J stacked, Fisher information
the sum of the surveys', dof = all fitted points - p).  The steady state enters as equality constraints of the same NLP (simultaneous
or "full-space" parameter estimation, Biegler 2010, *Nonlinear Programming: Concepts,
Algorithms, and Applications to Chemical Processes*, SIAM, ch. 9 and sections 7.4-7.5 for
the statistics), not as a nested solve; IPOPT gets CasADi's exact sparse Jacobian and
Hessian of the Lagrangian.  Variables are scaled like :class:`SteadyStateSolver`'s (each
state and aggregate by its value at the start point, with the same floor), theta by its
start value.

Observations y_j (what a survey measures; :class:`Observables` stacks them all):

* cumulative % passing of the product (discharge), of the mill contents (whole mill or one
  segment) and of the feed, per component and for the blend, at the survey's sizes:
  ``model.passing_at`` on the model's passing at its sieves (linear in log size);
* net power (kW), ore hold-up (t, total and per component), in-mill volumetric fraction of
  each component (ore volume V_c / sum V, the mill average).

Feed passing is not fitted: no model parameter acts on the feed (it is an input), so its
residuals are reported (``fitted=False``) but kept out of the objective and the
chi-square.  To use a measured feed as the model's feed, build the model from
:func:`config_with_survey_feed`.

Default standard deviations (weights are 1 / sigma^2; :data:`DEFAULT_SIGMAS`): 1 % passing
for every sized point (a good sieve analysis of a well-taken sample), 2 % of the measured
power (a motor power meter), 5 % of the measured hold-up (a load-cell mill weight, or a
crash stop), 0.02 for a volumetric fraction (assays of the crash-stop contents).  Override
them with ``weights``: group names ``passing_percent``, ``power_fraction``,
``holdup_fraction``, ``volumetric_fraction`` (values as here), or one stream label
(``product.hard``, sigma in % passing) or scalar quantity (``power_kw``, sigma in its unit).
Precedence: a stream/quantity key in ``weights``, then a sigma in the survey file, then the
group value.

Statistics (Bard 1974, *Nonlinear Parameter Estimation*, Academic Press, ch. 7; Bates and
Watts 1988, *Nonlinear Regression Analysis and Its Applications*, Wiley, section 2.3): with
r the weighted residuals and J = dr/dtheta along the steady-state manifold, obtained by the
implicit function theorem from the DAE Jacobians at the solution,

    dw/dtheta = -(dF/dw)^-1 dF/dtheta,   J = diag(1/sigma) H (dY/dx dx/dtheta + dY/dtheta),

(w = (x, z), F = (xdot, alg), H the interpolation of the model outputs Y to the survey
points), the covariance is cov = s^2 (J^T J)^-1.  By default s^2 is the reduced chi-square
2 f / (N - p) ("relative sigmas": the sigmas give the relative weights and the data's own
scatter the level, as scipy's ``curve_fit`` does by default); with ``absolute_sigma=True``
s^2 = 1 (the sigmas are trusted measurement errors).  Standard errors sqrt(diag(cov)),
correlation cov_ij / (se_i se_j), 95 % intervals theta +- t_{0.975, N-p} se (Student t;
the normal 1.96 when N - p is large).  These are linearised (Wald) intervals; an estimate
at a bound is flagged and its interval is not meaningful.

Acceptance (:mod:`gtmms_casadi.acceptance`): IPOPT's ``Solve_Succeeded``, or
``Solved_To_Acceptable_Level`` only when every constraint row (the scaled balances and the
filling cap) is within 1e-8 of its bounds; otherwise :class:`SolverError`, never an estimate.
``report()["solver"]`` carries ``max_residual`` and ``accepted_by``.  ``fit(...,
progress=True)`` prints one line per IPOPT iteration (throttled) on stderr.
"""

from __future__ import annotations

import datetime
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from gtmms_casadi.acceptance import Acceptance, accept, constraint_violation
from gtmms_casadi.errors import InputError, SolverError
from gtmms_casadi.quiet import IpoptProgress, quiet_casadi
from gtmms_casadi.steady_state import (DEFAULT_IPOPT_OPTIONS, MAX_FILLING, SteadyState,
                                       SteadyStateSolver)

from .observations import (DEFAULT_SIGMAS, ObservationSet, Observables,  # noqa: F401
                           model_observation, model_scalar, observation_set, passing_sigma,
                           scalar_sigma, sigma_settings, survey_inputs)
from .survey import BLEND, Survey

#: IPOPT settings of the calibration NLP.
FIT_IPOPT_OPTIONS = {
    **DEFAULT_IPOPT_OPTIONS,
    "ipopt.tol": 1e-12,
    "ipopt.acceptable_tol": 1e-9,
    "ipopt.max_iter": 300,
}

#: How the calibration NLP gets its Hessian (``Calibration(hessian=...)``, ``gtmms fit
#: --hessian``): "exact" (second derivatives of the whole steady-state model, which take most
#: of the build time and grow fast with the number of classes), "quasi-newton" (IPOPT's
#: limited-memory update, then the Gauss-Newton certificate below) and "auto" (quasi-Newton,
#: and the exact Hessian from the start if that does not converge).
HESSIAN_MODES = ("auto", "exact", "quasi-newton")

#: What the quasi-Newton solve adds to the IPOPT options: the limited-memory Hessian, and
#: fewer confirming iterations at the acceptable level (the certificate decides instead).
QUASI_NEWTON_OPTIONS = {"ipopt.hessian_approximation": "limited-memory",
                        "ipopt.acceptable_iter": 3}

#: A quasi-Newton estimate counts as converged when one Gauss-Newton step from it (exact
#: sensitivities) could lower the chi-square by at most this much.  |J delta|^2 is the
#: squared distance to the linearised optimum in the metric of the Fisher information, so
#: 1e-12 puts the estimate within 1e-6 standard errors (with s^2 = 1) of it; the measure of
#: the first-order condition J^T r = 0 does not depend on how the parameters are scaled.
OPTIMALITY_GAP_TOL = 1e-12

#: Gauss-Newton steps taken at most to close that gap after the quasi-Newton solve (they
#: converge linearly when the residuals are not small: about 3e-3 per step on a noisy survey).
MAX_POLISH_STEPS = 8

#: Default search range of a parameter: [start / DEFAULT_RANGE, start * DEFAULT_RANGE],
#: intersected with the parameter's declared range.
DEFAULT_RANGE = 10.0


# ----------------------------------------------------------------------------- result

def at_bound(estimate, lower, upper) -> np.ndarray:
    """True where an estimate sits on a finite bound (within 1e-6 of the bound's scale)."""
    lo, hi, est = np.asarray(lower), np.asarray(upper), np.asarray(estimate)
    span = np.where(np.isfinite(hi - lo), hi - lo, 0.0)
    scale = 1e-6 * np.maximum.reduce([np.ones_like(est), np.abs(np.where(np.isfinite(lo), lo, 0)),
                                      np.abs(np.where(np.isfinite(hi), hi, 0)), span])
    return (np.isfinite(lo) & (est - lo <= scale)) | (np.isfinite(hi) & (hi - est <= scale))


@dataclass
class FitResult:
    """The outcome of :meth:`Calibration.fit` (numbers in the parameters' units).

    ``names``, ``estimate``, ``start``, ``lower``, ``upper``: per parameter;
    ``standard_error``, ``covariance``, ``correlation``: Fisher-information statistics
    (module docstring; ``scale`` is s^2 and ``absolute_sigma`` says which);
    ``residuals``: one dict per survey point (measured, fitted, sigma, weighted residual,
    fitted=False for points kept out of the objective); ``steady_state``: the
    :class:`SteadyState` at the estimate; ``start_state``: at the start values.
    """

    names: list[str]
    estimate: np.ndarray
    start: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    standard_error: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    jacobian: np.ndarray
    objective: float
    chi_square: float
    dof: int
    scale: float
    absolute_sigma: bool
    residuals: list[dict]
    steady_state: SteadyState
    start_state: SteadyState
    survey: Survey
    #: what the returned estimate is (:data:`ESTIMATE_STATUSES`): "Solve_Succeeded" or
    #: "Solved_To_Acceptable_Level" (the exact Hessian: IPOPT's estimate, accepted by
    #: :mod:`gtmms_casadi.acceptance`), "Gauss_Newton_Certified" (the quasi-Newton Hessian:
    #: the estimate after the Gauss-Newton steps, certified)
    status: str
    #: all the iterations behind the estimate: IPOPT's plus the Gauss-Newton steps
    iterations: int
    wall_s: float
    notes: list[str] = field(default_factory=list)
    #: max scaled residual of the returned steady states (each survey's, Newton-polished at
    #: the estimate: the balances the reported outputs satisfy), and the clause of the
    #: acceptance rule that accepted IPOPT's point ("Solve_Succeeded",
    #: "Solved_To_Acceptable_Level"), or "gauss-newton certificate" where IPOPT's status is
    #: no acceptance (a quasi-Newton run stopped by its iteration limit)
    max_residual: float = float("nan")
    accepted_by: str = ""
    #: IPOPT's own outcome: its return status, iterations and the max scaled constraint
    #: violation of its final point (which the Gauss-Newton steps may have left)
    ipopt_status: str = ""
    ipopt_iterations: int = 0
    ipopt_max_residual: float = float("nan")
    #: the Hessian the estimate was found with ("exact" or "quasi-newton"), the chi-square
    #: decrease one more Gauss-Newton step could give (:data:`OPTIMALITY_GAP_TOL`), and the
    #: Gauss-Newton steps taken after the quasi-Newton solve
    hessian: str = "exact"
    optimality_gap: float = float("nan")
    gauss_newton_steps: int = 0
    #: a multi-survey fit (:meth:`Calibration.fit_many`): one :class:`SurveyPart` per
    #: survey (empty for one survey)
    parts: list = field(default_factory=list)

    @property
    def survey_names(self) -> str:
        """The survey's name, or the surveys' joined by " + "."""
        return " + ".join(p.survey.name for p in self.parts) if self.parts else self.survey.name

    @property
    def model(self):
        return self.steady_state.model

    @property
    def reduced_chi_square(self) -> float:
        return self.chi_square / self.dof if self.dof > 0 else float("nan")

    @property
    def t_value(self) -> float:
        """Two-sided 95 % quantile: Student t with N - p degrees of freedom (relative sigmas)
        or the normal 1.96 (absolute sigmas)."""
        from scipy import stats

        if self.absolute_sigma or self.dof <= 0:
            return float(stats.norm.ppf(0.975))
        return float(stats.t.ppf(0.975, self.dof))

    def confidence_interval(self, level_t: float | None = None) -> np.ndarray:
        """95 % intervals, shape (p, 2)."""
        t = self.t_value if level_t is None else level_t
        return np.column_stack([self.estimate - t * self.standard_error,
                                self.estimate + t * self.standard_error])

    @property
    def at_bound(self) -> np.ndarray:
        """True where an estimate sits on a finite bound (within 1e-6 of the bound's scale)."""
        return at_bound(self.estimate, self.lower, self.upper)

    def values(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.estimate)}

    def to_config(self):
        """The model's configuration with the fitted values written in (validated)."""
        return self.model.config.with_values(self.values())

    def provenance(self, name: str, date: str | None = None) -> str:
        i = self.names.index(name)
        date = date or datetime.date.today().isoformat()
        ci = self.confidence_interval()[i]
        bound = ", AT BOUND" if self.at_bound[i] else ""
        return (f"fitted to {self.survey_names} on {date}, se {self.standard_error[i]:.3g} "
                f"(95 % CI {ci[0]:.4g} .. {ci[1]:.4g}{bound}), start {self.start[i]:.6g}")

    def write_config(self, path, source_text: str | None = None, date: str | None = None):
        """Write the fitted configuration as TOML with a provenance comment per value; returns
        the text written at ``path``.

        With the original file text (default: read from the config's source if it is a
        file) only the fitted values are rewritten, comments kept; otherwise the config is
        written out whole by :func:`estimation.toml_writer.dump_toml`.  On a circuit each
        value goes to its own unit's table, and a value of a mill defined in its own file to
        a new copy of that file beside ``path`` (:meth:`fitted_texts`).
        """
        from pathlib import Path

        texts = self.fitted_texts(path, source_text, date)
        for target, text in texts.items():
            Path(target).write_text(text)
        return texts[Path(path)]

    def _provenances(self, date: str | None) -> dict:
        # six significant digits: far below any standard error, and readable
        return {n: (float(f"{v:.6g}"), self.provenance(n, date))
                for n, v in zip(self.names, self.estimate)}

    def fitted_texts(self, path, source_text: str | None = None,
                     date: str | None = None) -> dict:
        """{path: text} of the fitted configuration at ``path`` (and of each new mill file
        of a circuit's other mills: ``<path stem>.<unit>.toml``;
        :func:`estimation.toml_writer.fitted_texts`)."""
        from pathlib import Path

        from .toml_writer import dump_toml, fitted_texts, rewrite_values

        values = self._provenances(date)
        src = Path(self.model.config.source)
        if source_text is None and src.is_file():
            return fitted_texts(self.model.config, values, path)
        if source_text is None:
            raw = self.to_config().raw
            text = (f"# fitted to {self.survey_names} on {date or datetime.date.today()}\n"
                    + dump_toml(raw, comments={k: c for k, (_, c) in values.items()}))
        else:
            text = rewrite_values(source_text, values)
        return {Path(path): text}

    def report(self) -> dict:
        """JSON-ready summary (what ``gtmms fit --json`` writes)."""
        ci = self.confidence_interval()
        ss = self.steady_state
        out = {
            "status": self.status,
            "solver": {"name": "ipopt", "iterations": self.iterations, "wall_s": self.wall_s,
                       "max_residual": self.max_residual, "accepted_by": self.accepted_by,
                       "hessian": self.hessian, "optimality_gap": self.optimality_gap,
                       "gauss_newton_steps": self.gauss_newton_steps,
                       "ipopt_status": self.ipopt_status,
                       "ipopt_iterations": self.ipopt_iterations,
                       "ipopt_max_residual": self.ipopt_max_residual},
            "survey": self.survey_names,
            "config": self.model.config.name,
            "parameters": {
                n: {"estimate": float(self.estimate[i]), "start": float(self.start[i]),
                    "standard_error": float(self.standard_error[i]),
                    "ci95": [float(ci[i, 0]), float(ci[i, 1])],
                    "lower": float(self.lower[i]), "upper": float(self.upper[i]),
                    "at_bound": bool(self.at_bound[i]),
                    "unit": self.model.parameters[n].unit}
                for i, n in enumerate(self.names)},
            "correlation": {"names": self.names, "matrix": self.correlation.tolist()},
            "covariance_scale": {"s2": self.scale, "absolute_sigma": self.absolute_sigma},
            "chi_square": self.chi_square, "dof": self.dof,
            "reduced_chi_square": self.reduced_chi_square,
            "points": len(self.residuals),
            "residuals": self.residuals,
            "steady_state_at_estimate": _steady_summary(ss),
            "notes": self.notes,
        }
        if self.parts:
            out["surveys"] = [
                {"survey": p.survey.name, "chi_square": p.chi_square, "fitted_points": p.n_fitted,
                 "steady_state_at_estimate": _steady_summary(p.steady_state)}
                for p in self.parts]
        return out


def _steady_summary(ss) -> dict:
    """The steady state at the estimate: the primary mill's power, hold-up, filling, the
    product P80s and, on a circuit with several mills, each mill's power, filling and
    hold-up (``mills``)."""
    out = {"power_kW": ss.power_kw, "holdup_t": ss.holdup_t(), "filling": ss.filling,
           "p80_mm": {**{c: ss.p80_mm(c) for c in ss.components}, "blend": ss.p80_mm()}}
    if ss.model.is_circuit and len(ss.model.mill_names) > 1:
        out["mills"] = {name: {k: m[k] for k in ("power_kW", "filling_fraction", "holdup_t")}
                        for name, m in ss.report()["mills"].items()}
    return out


def _certificate_progress(label: str):
    """A progress line per Gauss-Newton measure of the certificate (``fit(progress=True)``):
    after IPOPT, and after each step taken."""
    from gtmms_casadi.quiet import progress_line

    def say(steps: int, chi2: float, gap: float) -> None:
        where = "at IPOPT's estimate" if steps == 0 else f"after Gauss-Newton step {steps}"
        verdict = "certified" if gap <= OPTIMALITY_GAP_TOL else "not yet"
        progress_line(f"fit to {label}: Gauss-Newton certificate {where}: chi-square "
                      f"{chi2:.6g}, one more step could lower it by {gap:.2g} "
                      f"(<= {OPTIMALITY_GAP_TOL:g}: {verdict})")
    return say


class _FitProgress(IpoptProgress):
    """IPOPT's progress lines of the fit, printed only when the objective has changed (to
    the 6 digits shown): L-BFGS at its acceptable level repeats one objective for several
    iterations while the dual infeasibility settles, and five equal lines said nothing.
    The last line says from which iteration the objective stayed where it is."""

    def start(self, *args, **kwargs) -> None:
        super().start(*args, **kwargs)
        self._shown = None          # the objective text of the last line printed
        self._objective = None      # ... of the last iteration
        self._since = 0             # the iteration from which it is unchanged

    def _report(self, arg):
        super()._report(arg)        # sets _last_values; may print the line
        objective = self._last_values.split(",")[0]
        if objective != self._objective:
            self._objective, self._since = objective, self.count - 1

    def _write(self, line: str) -> None:
        if ": iteration " in line:
            objective = self._last_values.split(",")[0]
            if objective == self._shown:
                return
            self._shown = objective
        elif 0 < self._since < self.count - 1:
            line += f" (the objective unchanged since iteration {self._since})"
        super()._write(line)


# ----------------------------------------------------------------------------- the fit

class Calibration:
    """The calibration NLP of one model and one parameter selection, built once.

    ``params``: parameter names (config key paths, ``model.parameters.names``).  The IPOPT
    solver is built per survey *layout* (which streams at which sizes, which scalars) and
    cached, so refits to new data of the same layout (other noise draws, other days of the
    same sampling campaign) reuse it.  :meth:`fit` fits one survey, :meth:`fit_many` several
    at once.  See the module docstring for the problem solved.
    """

    def __init__(self, model, params: list[str], ipopt_options: dict | None = None,
                 hessian: str = "auto"):
        if hessian not in HESSIAN_MODES:
            raise InputError(f"hessian must be one of {', '.join(HESSIAN_MODES)}; "
                             f"got {hessian!r}")
        if "ipopt.hessian_approximation" in (ipopt_options or {}):
            raise InputError("ipopt_options: choose the Hessian with hessian= (one of "
                             f"{', '.join(HESSIAN_MODES)}), not ipopt.hessian_approximation")
        self.hessian = hessian
        params = list(params)
        if not params:
            raise InputError("--params: choose at least one parameter to fit; the model has "
                             + ", ".join(model.parameters.names))
        for name in params:
            if name not in model.parameters:
                from gtmms_casadi.sensitivity import unit_parameter_hint

                raise InputError(f"--params: unknown model parameter {name!r}"
                                 f"{unit_parameter_hint(model, name)}; the model's parameters "
                                 f"are: {', '.join(model.parameters.names)}")
        if len(set(params)) != len(params):
            raise InputError(f"parameters given twice: {params}")
        self.model = model
        self.params = params
        self.index = np.array([model.parameters.index(n) for n in params])
        self.options = {**FIT_IPOPT_OPTIONS, **(ipopt_options or {})}
        self._solvers: dict = {}
        self._parts: dict = {}
        main = self._model_parts(model)
        self.steady, self.observables = main.steady, main.observables
        self.nx, self.nz = main.nx, main.nz
        self._dF = main.dF

    def _model_parts(self, model) -> "_ModelParts":
        """The steady-state solver, observables and DAE Jacobians of ``model`` (cached; a
        multi-survey fit with each survey's measured feed has one model per survey)."""
        parts = self._parts.get(id(model))
        if parts is None:
            if list(model.parameters.names) != list(self.model.parameters.names):
                raise InputError(f"{model.config.name}: not the parameters of "
                                 f"{self.model.config.name}; a joint fit needs one model "
                                 f"structure")
            parts = _ModelParts(model)
            self._parts[id(model)] = (parts, model)   # the model kept alive with its id
            return parts
        return parts[0]

    # --- bounds
    def default_bounds(self, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[start / 10, start * 10] within each parameter's declared range (and x_m below
        the grate aperture x_g)."""
        lo, hi = [], []
        P = self.model.parameters
        values = self.model.parameter_values()
        for name, s in zip(self.params, start):
            par = P[name]
            a, b = (s / DEFAULT_RANGE, s * DEFAULT_RANGE) if s > 0 else (par.lower, par.upper)
            a, b = max(a, par.lower), min(b, par.upper)
            if name == "discharge.xm_mm" and "discharge.xg_mm" not in self.params:
                b = min(b, 0.999 * values[P.index("discharge.xg_mm")])
            lo.append(a)
            hi.append(b)
        return np.array(lo), np.array(hi)

    def _bounds(self, start, bounds):
        lo, hi = self.default_bounds(start)
        for name, (a, b) in (bounds or {}).items():
            if name not in self.params:
                raise InputError(f"bounds given for {name!r}, which is not fitted "
                                 f"(fitted: {self.params})")
            i = self.params.index(name)
            par = self.model.parameters[name]
            a = par.lower if a is None else float(a)
            b = par.upper if b is None else float(b)
            if not (a < b) or a < par.lower or b > par.upper:
                raise InputError(f"bounds of {name}: need {par.lower} <= lower < upper <= "
                                 f"{par.upper}, got [{a}, {b}]")
            lo[i], hi[i] = a, b
        bad = (start < lo) | (start > hi)
        if np.any(bad):
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"start value of {self.params[i]} = {start[i]} outside its bounds "
                             f"[{lo[i]}, {hi[i]}]")
        return lo, hi

    # --- NLP
    def _solver(self, blocks: list, hessian: str = "exact"):
        """The IPOPT solver of one steady-state block per survey and shared parameters
        theta (cached per survey layout: which model, which points; and per Hessian)."""
        key = (hessian, *((id(b.parts), b.data.H.shape, b.data.H.tobytes()) for b in blocks))
        if key in self._solvers:
            return self._solvers[key]   # (solver, its progress callback)
        nt = len(self.params)
        t_hat = ca.SX.sym("theta", nt)
        t_scale = ca.SX.sym("theta_scale", nt)
        xs, gs, ps, f = [], [], [], 0
        for b in blocks:
            m, L, pt = b.parts.model, b.parts.model.layout, b.parts
            nw = pt.nx + pt.nz
            H = b.data.H
            w_hat = ca.SX.sym("w", nw)
            u = ca.SX.sym("u", L.inputs.size)
            p_all = ca.SX.sym("p", len(m.parameters))
            scale = ca.SX.sym("scale", nw)
            y_meas = ca.SX.sym("y", H.shape[0])
            inv_sigma = ca.SX.sym("inv_sigma", H.shape[0])   # 0 for points out of the objective
            w = scale * w_hat
            entries = [p_all[i] for i in range(len(m.parameters))]
            for j, i in enumerate(self.index):
                entries[i] = t_scale[j] * t_hat[j]
            p = ca.vertcat(*entries)
            xdot, alg = m.dae(w[:pt.nx], w[pt.nx:], u, p)
            gs.append(ca.vertcat(xdot / scale[:pt.nx], alg / scale[pt.nx:],
                                 *pt.fillings(w[pt.nx:])))
            y = pt.observables.function(w[:pt.nx], u, p)
            r = inv_sigma * (ca.mtimes(ca.DM(H), y) - y_meas)
            f = f + 0.5 * ca.sumsqr(r)
            xs.append(w_hat)
            ps.append(ca.vertcat(u, p_all, scale, y_meas, inv_sigma))
        x_all = ca.vertcat(*xs, t_hat)
        g = ca.vertcat(*gs)
        nlp = {"x": x_all, "f": f, "g": g, "p": ca.vertcat(t_scale, *ps)}
        opts = dict(self.options)
        if hessian == "quasi-newton":
            opts.update(QUASI_NEWTON_OPTIONS)
        opts["expand"] = True
        progress = _FitProgress(f"calibration_progress_{len(self._solvers)}", x_all.numel(),
                                g.numel(), nlp["p"].numel())
        opts["iteration_callback"] = progress
        solver = ca.nlpsol("calibration", "ipopt", nlp, opts)
        self._solvers[key] = (solver, progress)
        return self._solvers[key]

    def _block(self, survey: Survey, model, weights, start) -> "_Block":
        """One survey's part of the fit: its inputs, data and the steady state at the start."""
        parts = self._model_parts(model)
        m = parts.model
        u, notes = survey_inputs(m, survey)
        data = observation_set(m, survey, weights)
        p_start = m.parameter_values(start)
        try:
            ss0 = parts.steady.solve(u, p_start)
        except SolverError as exc:
            at = f" of {survey.name}" if len(self._parts) > 1 or model is not self.model else ""
            raise SolverError(f"no steady state{at} at the start values (before fitting): "
                              f"{exc.message}", exc.status, exc.stats) from exc
        w0 = np.concatenate([ss0.x, ss0.z])
        scale = np.maximum(np.abs(w0), parts.steady.scale_floor(u))
        return _Block(survey, parts, u, notes, data, p_start, ss0, w0, scale)

    def fit(self, survey: Survey, bounds: dict | None = None, weights: dict | None = None,
            start: dict | None = None, absolute_sigma: bool = False,
            progress: bool = False) -> FitResult:
        """Fit the parameters to ``survey``.

        ``bounds``: {name: (lower, upper)} (None for the declared limit; default
        :meth:`default_bounds`); ``weights``: sigma overrides (module docstring);
        ``start``: {name: value} start values (default: the config's);
        ``absolute_sigma``: covariance with s^2 = 1 instead of the reduced chi-square;
        ``progress``: one line per IPOPT iteration on stderr (iteration, objective = half
        the chi-square, largest scaled constraint violation).
        Raises :class:`SolverError` if IPOPT does not converge, or stops at the acceptable
        level without meeting the acceptance rule (:mod:`gtmms_casadi.acceptance`).
        """
        return self._fit([survey], [self.model], bounds, weights, start, absolute_sigma,
                         progress)

    def fit_many(self, surveys: list, bounds: dict | None = None,
                 weights: dict | None = None, start: dict | None = None,
                 absolute_sigma: bool = False, progress: bool = False,
                 models: list | None = None) -> FitResult:
        """Fit the parameters to several surveys at once: one steady state per survey (each
        at its own inputs: feed rate, blend, water, speed), the parameters shared, the
        objective the sum of the surveys' (one NLP).

        ``models``: one model per survey (e.g. each built from
        :func:`config_with_survey_feed`, so that each survey's measured feed is its model's
        feed); default this calibration's model for every survey.  Other arguments as
        :meth:`fit` (``weights`` apply to every survey).  The result's ``parts`` hold each
        survey's steady state and chi-square; ``steady_state`` and ``survey`` are the first
        survey's.
        """
        surveys = list(surveys)
        if not surveys:
            raise InputError("fit: no survey")
        names = [s.name for s in surveys]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise InputError(f"survey {sorted(dup)[0]} given twice")
        models = [self.model] * len(surveys) if models is None else list(models)
        if len(models) != len(surveys):
            raise InputError(f"{len(models)} models for {len(surveys)} surveys")
        return self._fit(surveys, models, bounds, _weights_per_survey(surveys, weights), start,
                         absolute_sigma, progress)

    def _fit(self, surveys, models, bounds, weights, start, absolute_sigma, progress):
        """``weights``: one dict for all surveys, or a list of one per survey."""
        t0 = time.perf_counter()
        blocks, theta0, lo, hi = self._prepare(surveys, models, bounds, weights, start)
        modes = ("quasi-newton", "exact") if self.hessian == "auto" else (self.hessian,)
        fallback = []
        for k, mode in enumerate(modes):
            try:
                theta, status, stats, acceptance = self._solve(blocks, theta0, lo, hi, mode,
                                                               progress)
                self._at_estimate(blocks, theta)
                theta, gap, steps = self._certify(blocks, theta, lo, hi, mode, status, stats,
                                                  progress)
                break
            except SolverError as exc:
                if k == len(modes) - 1:
                    raise
                # the exact Hessian is slower to build but converges where L-BFGS stalls
                fallback.append(f"the quasi-Newton fit was not accepted ({exc.message}); "
                                f"solved again with the exact Hessian")
        result = self._statistics(blocks, theta, theta0, lo, hi, absolute_sigma)
        _describe_estimate(result, blocks, mode, status, stats, acceptance, gap, steps)
        result.wall_s = time.perf_counter() - t0
        limited = self._filling_limited(blocks)
        if limited:
            fallback.append(f"the estimate holds the mill at its filling limit "
                            f"({', '.join(limited)}): a bound of the fit is active there")
        result.notes = fallback + self._notes(blocks)
        return result

    def _prepare(self, surveys, models, bounds, weights, start):
        """Each survey's block, the start values and the search range of the parameters."""
        per = weights if isinstance(weights, list) else [weights] * len(surveys)
        blocks = [self._block(sv, m, w, start) for sv, m, w in zip(surveys, models, per)]
        theta0 = blocks[0].p_start[self.index].copy()
        for b in blocks[1:]:
            if not np.allclose(b.p_start[self.index], theta0, rtol=1e-12, atol=0):
                raise InputError(f"{b.survey.name}: its model starts the parameters at other "
                                 f"values than {blocks[0].survey.name}'s")
        lo, hi = self._bounds(theta0, bounds)
        n_fit = sum(b.data.n_fitted for b in blocks)
        if n_fit < len(self.params):
            what = blocks[0].survey.name if len(blocks) == 1 else "the surveys"
            raise InputError(f"{what}: {n_fit} fitted measurements cannot determine "
                             f"{len(self.params)} parameters")
        return blocks, theta0, lo, hi

    def _solve(self, blocks, theta0, lo, hi, hessian, progress):
        """Solve the calibration NLP (IPOPT) with the given Hessian: the estimate theta, the
        status, IPOPT's statistics and the acceptance (raises :class:`SolverError`)."""
        t_scale = np.where(np.abs(theta0) > 0, np.abs(theta0), 1.0)
        solver, monitor = self._solver(blocks, hessian)
        x0, lbx, ubx, lbg, ubg, pv = [], [], [], [], [], [t_scale]
        for b in blocks:
            nb = b.parts.nx + b.parts.nz
            inv_sigma = np.where(b.data.fitted, 1.0 / b.data.sigma, 0.0)
            x0.append(b.w0 / b.scale)
            lbx.append(np.zeros(nb))
            ubx.append(np.full(nb, np.inf))
            caps = b.parts.filling_caps(b.u)
            lbg.append(np.zeros(nb + len(caps)))
            ubg.append(np.concatenate([np.zeros(nb), np.asarray(caps) / MAX_FILLING]))
            pv.append(np.concatenate([b.u, b.p_start, b.scale, b.data.measured, inv_sigma]))
        lbg, ubg = np.concatenate(lbg), np.concatenate(ubg)
        label = self._label(blocks)
        if progress:
            from gtmms_casadi.quiet import progress_line

            how = ("quasi-Newton (L-BFGS) IPOPT, then the Gauss-Newton certificate"
                   if hessian == "quasi-newton" else "IPOPT with the exact Hessian")
            progress_line(f"fit to {label}: {how}")
            monitor.start(f"fit to {label}", lbg, ubg, unit="(half chi-square)")
        try:
            with quiet_casadi("calibration"):
                sol = solver(x0=np.concatenate([*x0, theta0 / t_scale]), p=np.concatenate(pv),
                             lbx=np.concatenate([*lbx, lo / t_scale]),
                             ubx=np.concatenate([*ubx, hi / t_scale]), lbg=lbg, ubg=ubg)
        finally:
            stats = solver.stats()
            monitor.stop(stats.get("return_status") if progress else None)
        status = stats.get("return_status", "unknown")
        what = f"calibration to {label}"
        # L-BFGS may run out of iterations on a poorly conditioned fit: its parameters are
        # kept, the steady states solved again at them (Newton) and the Gauss-Newton steps
        # and certificate decide (_certify), the exact Hessian if they fail
        to_certify = hessian == "quasi-newton" and status == "Maximum_Iterations_Exceeded"
        if status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level") and not to_certify:
            raise SolverError(f"{what} did not converge after {stats.get('iter_count', -1)} "
                              f"IPOPT iterations", status, stats)
        violation = constraint_violation(np.array(sol["g"].full()).ravel(), lbg, ubg)
        if to_certify:
            acceptance = Acceptance("gauss-newton certificate", status, violation)
        else:
            acceptance = accept(status, violation, what=what, stats=stats)
        v = np.array(sol["x"].full()).ravel()
        theta = np.clip(v[len(v) - len(self.params):] * t_scale, lo, hi)
        offset = 0
        for b in blocks:               # the NLP's states start the polished steady states
            nb = b.parts.nx + b.parts.nz
            b.w_nlp = v[offset:offset + b.parts.nx] * b.scale[:b.parts.nx]
            offset += nb
        return theta, status, stats, acceptance

    @staticmethod
    def _label(blocks) -> str:
        return " + ".join(b.survey.name for b in blocks)

    def _at_estimate(self, blocks, theta, warm: bool = False) -> None:
        """Each block's steady state (polished by Newton) and weighted Jacobian at theta."""
        for b in blocks:
            p_hat = b.p_start.copy()
            p_hat[self.index] = theta
            guess = b.ss if warm else b.w_nlp
            b.ss = b.parts.steady.solve(b.u, p_hat, guess=guess)
            b.J = b.parts.weighted_jacobian(b.ss, b.data, self.index)

    def _weighted_residuals(self, blocks) -> np.ndarray:
        """(model - survey) / sigma of every fitted point of every block, at its ``ss``."""
        out = []
        for b in blocks:
            y = b.data.H @ b.parts.observables.evaluate(b.ss.x, b.ss.u, b.ss.p)
            out.append(((y - b.data.measured) / b.data.sigma)[b.data.fitted])
        return np.concatenate(out)

    def _gauss_newton_step(self, blocks, theta, lo, hi):
        """The Gauss-Newton step inside the search range, the chi-square decrease it predicts
        and the chi-square.

        The step minimises |r + J d|^2 over lo <= theta + d <= hi (bounded-variable least
        squares), so a parameter on a bound leaves it only when that lowers the chi-square;
        the predicted decrease -(2 r^T J d + |J d|^2) is 0 exactly at a first-order (KKT)
        point of the fit, and |J d|^2 where no bound is active.
        """
        from scipy.optimize import lsq_linear

        r = self._weighted_residuals(blocks)
        J = np.vstack([b.J for b in blocks])
        step = lsq_linear(J, -r, bounds=(lo - theta, hi - theta), method="bvls").x
        jd = J @ step
        predicted = max(-(2.0 * float(r @ jd) + float(jd @ jd)), 0.0)
        return step, predicted, float(r @ r)

    def _filling_limited(self, blocks) -> list[str]:
        """The surveys whose steady state at the estimate holds a mill on its filling limit
        (where the fit's inequality is active and the reduced view of the certificate does not
        hold); on a circuit, any of its GTMMS mills, named."""
        out = []
        for b in blocks:
            at = b.parts.mills_at_filling_limit(b.ss)
            if at:
                out.append(b.survey.name if at == [None] else
                           f"{b.survey.name}: {', '.join(n or 'the primary mill' for n in at)}")
        return out

    def _certify(self, blocks, theta, lo, hi, hessian, status, stats, progress=False):
        """The estimate, its optimality gap and the Gauss-Newton steps taken.

        A quasi-Newton estimate is taken a few Gauss-Newton steps further (each a Newton
        polish of the steady states and exact sensitivities) until one more step could lower
        the chi-square by at most :data:`OPTIMALITY_GAP_TOL`, else :class:`SolverError`.  The
        exact-Hessian estimate is only measured.
        """
        limited = self._filling_limited(blocks)
        if limited:
            if hessian == "quasi-newton":
                raise SolverError(
                    f"calibration to {self._label(blocks)}: the estimate holds the mill at its "
                    f"filling limit ({', '.join(limited)}), where the Gauss-Newton certificate "
                    f"does not apply", status, stats)
            return theta, float("nan"), 0
        delta, gap, chi2 = self._gauss_newton_step(blocks, theta, lo, hi)
        steps = 0
        say = _certificate_progress(self._label(blocks)) if progress else (lambda *a: None)
        say(steps, chi2, gap)
        while hessian == "quasi-newton" and gap > OPTIMALITY_GAP_TOL and steps < MAX_POLISH_STEPS:
            improved = None
            for damping in (1.0, 0.5, 0.25):
                trial = np.clip(theta + damping * delta, lo, hi)
                try:
                    self._at_estimate(blocks, trial, warm=True)
                except SolverError:        # e.g. a full step past the filling limit
                    continue
                new = self._gauss_newton_step(blocks, trial, lo, hi)
                if new[2] <= chi2 + 1e-12 * max(chi2, 1.0):
                    improved = (trial, *new)
                    break
            if improved is None:
                # no step lowers the chi-square: back to the best point, and the gap decides
                self._at_estimate(blocks, theta, warm=True)
                break
            theta, delta, gap, chi2 = improved
            steps += 1
            say(steps, chi2, gap)
        if hessian == "quasi-newton" and gap > OPTIMALITY_GAP_TOL:
            raise SolverError(
                f"calibration to {self._label(blocks)}: after the quasi-Newton solve and "
                f"{steps} Gauss-Newton steps one more step could still lower the chi-square "
                f"by {gap:.3g} (> {OPTIMALITY_GAP_TOL:g}): not converged", status, stats)
        return theta, gap, steps

    @staticmethod
    def _notes(blocks) -> list[str]:
        notes = []
        for b in blocks:
            at = f"{b.survey.name}: " if len(blocks) > 1 else ""
            notes += [at + n for n in b.notes]
            if np.any(~b.data.fitted):
                notes.append(at + f"{int(np.sum(~b.data.fitted))} feed points compared, not "
                             f"fitted (no parameter acts on the feed)")
        return notes

    # --- sensitivities and statistics
    def sensitivities(self, ss: SteadyState) -> np.ndarray:
        """dY/dtheta along the steady-state manifold (implicit function theorem), (nY, p)."""
        return self._model_parts(ss.model).sensitivities(ss, self.index)

    def weighted_jacobian(self, ss: SteadyState, data: ObservationSet) -> np.ndarray:
        """J = d r / d theta of the weighted residuals in the objective (rows: fitted points)."""
        return self._model_parts(ss.model).weighted_jacobian(ss, data, self.index)

    def residuals(self, ss: SteadyState, data: ObservationSet) -> np.ndarray:
        """Weighted residuals (model - measured) / sigma of the fitted points."""
        y = data.H @ self._model_parts(ss.model).observables.evaluate(ss.x, ss.u, ss.p)
        return ((y - data.measured) / data.sigma)[data.fitted]

    def _statistics(self, blocks, theta, theta0, lo, hi, absolute_sigma):
        multi = len(blocks) > 1
        residuals, parts, r_fit, J = [], [], [], []
        for b in blocks:
            obs = b.parts.observables
            data = b.data
            y = data.H @ obs.evaluate(b.ss.x, b.ss.u, b.ss.p)
            y0 = data.H @ obs.evaluate(b.ss0.x, b.ss0.u, b.ss0.p)
            r_all = (y - data.measured) / data.sigma
            r_fit.append(r_all[data.fitted])
            J.append(b.J)
            for lab, meas, fit_v, start_v, sig, ra, ok in zip(data.labels, data.measured, y,
                                                                y0, data.sigma, r_all,
                                                                data.fitted):
                row = {**lab, "measured": float(meas), "fitted": float(fit_v),
                       "start": float(start_v), "sigma": float(sig),
                       "weighted_residual": float(ra), "fitted_in_objective": bool(ok)}
                if multi:
                    row = {"survey": b.survey.name, **row}
                residuals.append(row)
            chi_b = float(r_all[data.fitted] @ r_all[data.fitted])
            parts.append(SurveyPart(b.survey, b.ss, b.ss0, chi_b, data.n_fitted))
        r = np.concatenate(r_fit)
        J = np.vstack(J)
        chi2 = float(r @ r)
        n_fit = sum(b.data.n_fitted for b in blocks)
        dof = n_fit - len(self.params)
        s2 = 1.0 if absolute_sigma else (chi2 / dof if dof > 0 else float("nan"))
        fisher = J.T @ J
        try:
            inv = np.linalg.inv(fisher)
            if not np.all(np.isfinite(inv)) or np.linalg.cond(fisher) > 1e14:
                raise np.linalg.LinAlgError
        except np.linalg.LinAlgError:
            inv = np.full_like(fisher, np.nan)
        cov = s2 * inv
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov / np.outer(se, se)
        first = blocks[0]
        return FitResult(
            names=list(self.params), estimate=theta, start=theta0, lower=lo, upper=hi,
            standard_error=se, covariance=cov, correlation=corr, jacobian=J,
            objective=0.5 * chi2, chi_square=chi2, dof=dof, scale=float(s2),
            absolute_sigma=absolute_sigma, residuals=residuals, steady_state=first.ss,
            start_state=first.ss0, survey=first.survey, status="", iterations=0, wall_s=0.0,
            parts=parts if multi else [])


#: What a returned estimate can be (``FitResult.status``).
ESTIMATE_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Gauss_Newton_Certified")


def _describe_estimate(result, blocks, mode, status, stats, acceptance, gap, steps) -> None:
    """Fill the result's status, iterations and residual so that they describe the returned
    estimate, not IPOPT's last point: a quasi-Newton estimate is the one the Gauss-Newton
    steps and certificate accepted (IPOPT may have stopped at its iteration limit, with a
    constraint violation its point had and the Newton-polished steady states do not)."""
    result.hessian, result.optimality_gap, result.gauss_newton_steps = mode, gap, steps
    result.ipopt_status = status
    result.ipopt_iterations = int(stats.get("iter_count", -1))
    result.ipopt_max_residual = acceptance.max_residual
    result.iterations = result.ipopt_iterations + steps
    result.max_residual = max(float(b.ss.residual) for b in blocks)
    result.accepted_by = acceptance.accepted_by
    result.status = "Gauss_Newton_Certified" if mode == "quasi-newton" else status


def _weights_per_survey(surveys, weights) -> list:
    """Sigma overrides of a joint fit: the groups apply to every survey, a stream or quantity
    key to the surveys that have it (and must be in at least one)."""
    w = dict(weights or {})
    groups = {k: v for k, v in w.items() if k in DEFAULT_SIGMAS}
    named = {k: v for k, v in w.items() if k not in DEFAULT_SIGMAS}
    out = []
    for sv in surveys:
        keys = {s.key.label for s in sv.streams} | set(sv.scalars)
        out.append({**groups, **{k: v for k, v in named.items() if k in keys}})
    for k in named:
        if not any(k in o for o in out):
            raise InputError(f"weights: {k!r} is neither a sigma group {list(DEFAULT_SIGMAS)} "
                             f"nor a stream or quantity of any of the surveys")
    return out


# ----------------------------------------------------------------------------- filling caps

def _capped_units(model) -> list:
    """The circuit's other mills with a filling limit (the GTMMS mills; the steady state's
    own rule, :class:`SteadyStateSolver`)."""
    return [unit for unit in model.mill_units if hasattr(unit, "model")]


def mill_fillings(model, z) -> list:
    """The filling rows of the fit's NLP (each J over MAX_FILLING): the configuration's own
    mill's and every capped mill unit's, as expressions of the lifted variables z (numbers
    for a numeric z)."""
    L = model.layout
    rows = [model.lifted_power_and_filling(z)[1] / MAX_FILLING]
    for unit in _capped_units(model):
        block = z[L.lifted.slice(f"unit:{unit.name}")]
        rows.append(unit.model.lifted_power_and_filling(block)[1] / MAX_FILLING)
    return rows


def filling_caps(steady: SteadyStateSolver, u) -> list[float]:
    """The filling caps (J) at inputs u, in the order of :func:`mill_fillings`: the
    steady-state solver's (the power models' domains at each mill's speed)."""
    return [steady.filling_cap(u), *steady.unit_filling_caps(u)]


def mills_at_filling_limit(steady: SteadyStateSolver, ss: SteadyState) -> list:
    """The mills on their filling caps at ``ss``: None for the configuration's own mill, the
    unit name of another."""
    model = ss.model
    fill = [ss.filling] + [MAX_FILLING * float(f) for f in mill_fillings(model, ss.z)[1:]]
    names = [None] + [unit.name for unit in _capped_units(model)]
    return [n for n, f, cap in zip(names, fill, filling_caps(steady, ss.u))
            if f >= (1.0 - 1e-6) * cap]


class _ModelParts:
    """What the fit needs of one model: its steady-state solver, observables and the DAE
    residual's Jacobians (for the implicit-function sensitivities)."""

    def __init__(self, model):
        self.model = model
        self.steady = SteadyStateSolver(model)
        self.observables = Observables.of(model)
        L = model.layout
        self.nx, self.nz = L.state.size, L.lifted.size
        w = ca.SX.sym("w", self.nx + self.nz)
        u = ca.SX.sym("u", L.inputs.size)
        p = ca.SX.sym("p", len(model.parameters))
        xd, al = model.dae(w[:self.nx], w[self.nx:], u, p)
        res = ca.vertcat(xd, al)
        self.dF = ca.Function("dF", [w, u, p], [ca.jacobian(res, w), ca.jacobian(res, p)])

    def fillings(self, z) -> list:
        return mill_fillings(self.model, z)

    def filling_caps(self, u) -> list[float]:
        return filling_caps(self.steady, u)

    def mills_at_filling_limit(self, ss: SteadyState) -> list:
        return mills_at_filling_limit(self.steady, ss)

    def sensitivities(self, ss: SteadyState, index) -> np.ndarray:
        import scipy.sparse as sp
        import scipy.sparse.linalg as spla

        w = np.concatenate([ss.x, ss.z])
        Fw, Fp = self.dF(w, ss.u, ss.p)
        Fw = sp.csc_matrix(Fw.sparse())
        Ft = np.array(Fp.full())[:, index]
        dw = -spla.splu(Fw).solve(Ft)
        dx = dw[:self.nx]
        Yx = np.array(self.observables.jac_x(ss.x, ss.u, ss.p).full())
        Yp = np.array(self.observables.jac_p(ss.x, ss.u, ss.p).full())[:, index]
        return Yx @ dx + Yp

    def weighted_jacobian(self, ss: SteadyState, data: ObservationSet, index) -> np.ndarray:
        S = self.sensitivities(ss, index)
        return (data.H @ S)[data.fitted] / data.sigma[data.fitted, None]


@dataclass
class _Block:
    """One survey of a fit: its model's parts, inputs, data, start point (and, after the
    solve, ``ss`` and ``J``)."""

    survey: Survey
    parts: _ModelParts
    u: np.ndarray
    notes: list
    data: ObservationSet
    p_start: np.ndarray
    ss0: SteadyState
    w0: np.ndarray
    scale: np.ndarray
    ss: SteadyState | None = None
    J: np.ndarray | None = None
    w_nlp: np.ndarray | None = None


@dataclass
class SurveyPart:
    """One survey of a multi-survey fit: its steady state at the estimate and at the start,
    its chi-square and number of fitted points."""

    survey: Survey
    steady_state: SteadyState
    start_state: SteadyState
    chi_square: float
    n_fitted: int


def fit(model, survey: Survey, params: list[str], bounds: dict | None = None,
        weights: dict | None = None, start: dict | None = None,
        absolute_sigma: bool = False, progress: bool = False) -> FitResult:
    """One-off fit (builds a :class:`Calibration`; reuse that for several surveys)."""
    return Calibration(model, params).fit(survey, bounds=bounds, weights=weights, start=start,
                                          absolute_sigma=absolute_sigma, progress=progress)


def config_with_survey_feed(config, survey: Survey):
    """The config with the survey's measured feed size distribution of each component as
    the model's feed (``components.<c>.feed_sizes_mm`` / ``feed_passing_percent``).

    Only per-component feed columns are used; a ``feed.blend`` column stays a comparison.
    The measured distribution must reach 100 % at its top size (a feed has a top size).
    """
    values = {}
    for s in survey.streams:
        if s.key.stream != "feed" or s.key.component == BLEND:
            continue
        c = s.key.component
        if c not in config.components:
            raise InputError(f"{survey.name}: feed.{c}: no component {c!r} in the configuration")
        if s.passing_percent[0] < 100.0 - 1e-9:
            raise InputError(f"{survey.name}: feed.{c}: the coarsest size must pass 100 % to "
                             f"serve as the model's feed, got {s.passing_percent[0]:g} %")
        values[f"components.{c}.feed_sizes_mm"] = [float(x) for x in s.sizes_mm]
        values[f"components.{c}.feed_passing_percent"] = [float(x) for x in s.passing_percent]
    return config.with_values(values) if values else config
