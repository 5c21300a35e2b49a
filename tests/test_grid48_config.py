"""The calibrated 48-class LKAB config (examples/lkab_ka2_fitted_48.toml, docs/grid.md).

The fitted file must be the 48-class grid of examples/lkab_ka2.toml with only the three fitted
values changed, and its values must be the fit's minimum: there the Newton step of the survey
fit's chi-square (the survey's sigmas, 3 points of % passing, as the file's header says; by
central differences of warm-started steady states) is a tiny fraction of each standard error,
while from the 24-class fit's values on the same grid it is not (so the check can fail).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from estimation.observations import Observables, observation_set, survey_inputs
from estimation.survey import read_survey
from gtmms_casadi.config import load_config
from gtmms_casadi.mill import MillModel
from gtmms_casadi.steady_state import SteadyStateSolver

ROOT = Path(__file__).resolve().parent.parent
GRID48 = ROOT / "examples" / "lkab_ka2_48.toml"
FITTED48 = ROOT / "examples" / "lkab_ka2_fitted_48.toml"
BASE = ROOT / "examples" / "lkab_ka2.toml"
FITTED24 = ROOT / "examples" / "lkab_ka2_fitted.toml"
SURVEY = ROOT / "examples" / "surveys" / "lkab_ka2_paper.csv"
PARAMS = ["appearance.magnetite.e_top_kwh_t", "appearance.silicate.e_top_kwh_t",
          "breakage.efficiency"]


def _toml(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def _without(data: dict, paths) -> dict:
    """``data`` with the key paths ``paths`` ("a.b.c") removed (a deep copy)."""
    import copy

    out = copy.deepcopy(data)
    for path in paths:
        *head, last = path.split(".")
        table = out
        for key in head:
            table = table[key]
        table.pop(last, None)
    return out


def test_48_class_configs_differ_from_the_shipped_only_in_grid_and_fitted_values():
    grid, base, fitted = _toml(GRID48), _toml(BASE), _toml(FITTED48)
    assert load_config(GRID48).size_classes.n == 48
    assert load_config(FITTED48).size_classes.n == 48
    # the grid file: the shipped unfitted config with a 48-class ratio and its own name
    assert _without(grid, ["sizes.ratio", "model.name"]) == _without(base, ["model.name"])
    # the fitted file: the grid file with the three fitted values and its own name
    assert (_without(fitted, [*PARAMS, "model.name"])
            == _without(grid, [*PARAMS, "model.name"]))
    assert all(_get(fitted, p) != _get(grid, p) for p in PARAMS)


def _get(data: dict, path: str):
    for key in path.split("."):
        data = data[key]
    return data


class SurveyFit:
    """The chi-square of the survey fit (the survey's sigmas, 3 points of % passing, as the
    fitted file's header says) as a function of the fitted parameters: each evaluation a
    steady state warm-started from the fitted one, its observables against the survey."""

    def __init__(self, model: MillModel):
        survey = read_survey(SURVEY)
        self.model = model
        self.solver = SteadyStateSolver(model)
        self.u, _ = survey_inputs(model, survey)
        self.data = observation_set(model, survey, {"passing_percent": 3.0})
        self.observables = Observables.of(model)
        self.ss = self.solver.solve(self.u)
        self.theta = np.array([float(_get(model.config.raw, p)) for p in PARAMS])

    def chi_square(self, theta) -> float:
        p = self.model.parameter_values(dict(zip(PARAMS, map(float, theta), strict=True)))
        ss = self.solver.solve(self.u, p, guess=self.ss)
        y = self.data.H @ self.observables.evaluate(ss.x, ss.u, ss.p)
        r = ((y - self.data.measured) / self.data.sigma)[self.data.fitted]
        return float(r @ r)

    def newton_step(self, theta, rel_h: float = 0.005) -> tuple[np.ndarray, np.ndarray]:
        """The Newton step of the chi-square from ``theta`` by central differences (steps h
        of 0.5 % of each value, about 0.03 standard errors: truncation far below the
        checks), in standard errors, and the standard errors (absolute sigmas: the
        covariance 2 H^-1 of the chi-square's Hessian H). 19 warm steady states."""
        m = len(theta)
        h = rel_h * np.abs(theta)
        E = np.diag(h)
        f0 = self.chi_square(theta)
        grad, hess = np.zeros(m), np.zeros((m, m))
        for i in range(m):
            up, down = self.chi_square(theta + E[i]), self.chi_square(theta - E[i])
            grad[i] = (up - down) / (2.0 * h[i])
            hess[i, i] = (up - 2.0 * f0 + down) / h[i] ** 2
            for k in range(i):
                quad = [self.chi_square(theta + si * E[i] + sk * E[k])
                        for si, sk in ((1, 1), (1, -1), (-1, 1), (-1, -1))]
                hess[i, k] = hess[k, i] = (quad[0] - quad[1] - quad[2] + quad[3]) / (
                    4.0 * h[i] * h[k])
        se = np.sqrt(np.diag(2.0 * np.linalg.inv(hess)))
        return -np.linalg.solve(hess, grad) / se, se


@pytest.fixture(scope="module")
def fit48():
    return SurveyFit(MillModel(load_config(FITTED48)))


@pytest.mark.slow   # the 48-class model and its steady state: ~6 s of CPU, more under load
def test_fitted_48_class_values_are_the_survey_fits_minimum(fit48):
    steps, se = fit48.newton_step(fit48.theta)
    # values written to 6 significant digits: the minimum is a tiny fraction of a standard
    # error away (these are the full Hessian's, about 0.9 times the Gauss-Newton ones the
    # file's comments state: the residuals are not zero)
    assert np.all(np.abs(steps) < 0.01), (steps, se)
    # the chi-square the header states
    stated = re.search(r"The fit's chi-square: ([0-9.]+)", FITTED48.read_text())
    chi2 = fit48.chi_square(fit48.theta)
    assert stated and abs(float(stated.group(1)) - chi2) < 1e-3, chi2


@pytest.mark.slow
def test_the_24_class_values_are_not_the_48_class_minimum(fit48):
    """The check above can fail: the shipped 24-class fit's values on the 48-class grid are
    more than a tenth of a standard error off the minimum."""
    theta24 = np.array([float(_get(_toml(FITTED24), p)) for p in PARAMS])
    steps, _ = fit48.newton_step(theta24)
    assert np.max(np.abs(steps)) > 0.1, steps
