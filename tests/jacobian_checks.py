"""A structured Jacobian against its automatic-differentiation form, for the tests of the
model's and the circuit's Jacobians (tests/test_cheaper_residual.py,
tests/test_circuit_jacobian.py)."""

from __future__ import annotations

import numpy as np

from gtmms_casadi.steady_state import SteadyStateSolver


def assert_same_jacobian(model, ad, chain, *, seed: int, spread: float, draws: int) -> None:
    """Every output of ``chain`` equals ``ad``'s to 1e-12 of each row's largest entry, finite,
    at ``draws`` states log-normally perturbed by ``spread`` about the steady state (and
    their aggregates by 0.05)."""
    x0 = np.asarray(SteadyStateSolver(model).solve().x, dtype=float)
    u, p = model.inputs(), model.parameter_values()
    rng = np.random.default_rng(seed)
    for _ in range(draws):
        x = x0 * np.exp(rng.normal(0.0, spread, x0.size))
        z = np.asarray(model.aggregates(x, u, p).full()).ravel()
        z = z * np.exp(rng.normal(0.0, 0.05, z.size))
        for a, b in zip(ad(x, z, u, p), chain(x, z, u, p)):
            a, b = a.full(), b.full()
            assert np.all(np.isfinite(b))
            row = np.abs(a).max(axis=1, keepdims=True)
            assert np.all(np.abs(b - a) <= 1e-12 * row)
