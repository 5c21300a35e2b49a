"""The first iterate of a condensed MPC step at a new sample (:class:`ocp.condensed.CondensedMPC`):
the previous solution shifted by a sample and, with ``CondensedOptions.linear_start``, moved
by one QP on the previous sample's prediction linearised to the new state and disturbance
estimates (:func:`ocp.prediction.linearised_prediction`: no simulation) before the first
prediction is simulated.  A mixin of :class:`~ocp.condensed.CondensedMPC`; its measured
effect is in :mod:`ocp.condensed`'s docstring and docs/mpc.md ("Step time")."""

from __future__ import annotations

from typing import TYPE_CHECKING

from gtmms_casadi.errors import SolverError

if TYPE_CHECKING:
    from .prediction import Prediction


class SampleStart:
    """The first iterate and its prediction of a sample (module docstring)."""

    def _start(self, V, W, x_hat, d_hat, ctx):
        """(V, prediction, QPs before it): the first iterate and its prediction - with
        ``linear_start`` (a warm step, not real-time iteration) moved first by the QP of
        :meth:`_linear_start`, and back at the shifted moves V if its prediction fails."""
        o = self.options
        if o.linear_start and not o.rti and W is not None:
            V1, W1, n_lin = self._linear_start(V, W, x_hat, d_hat, ctx)
            if n_lin:
                try:
                    return V1, self._first_prediction(V1, W1, x_hat, d_hat, ctx), n_lin
                except SolverError:
                    pass            # Newton failed at the moved start: from the shifted moves
        return V, self._first_prediction(V, W, x_hat, d_hat, ctx), 0

    def _linear_start(self, V, W, x_hat, d_hat, ctx):
        """(V, W, QPs solved): the first iterate moved by a QP on the previous sample's
        prediction linearised to the new state and disturbance estimates
        (:meth:`HorizonPredictor.linearised`: no simulation), W its trajectory; (V, W, 0)
        unchanged when there is no such prediction or the QP fails."""
        prev = self._warm[2] if self._warm is not None else None
        if prev is None:
            return V, W, 0
        plan = self._plan(V, ctx)
        plan[:, 1] += d_hat
        lin = self.predictor.linearised(prev, x_hat, plan)
        if lin is None:
            return V, W, 0
        try:
            q, _, _ = self._qp_solve(self._qp_data(V, lin, ctx), ctx, None)
        except SolverError:
            return V, W, 0
        V1 = q[:self.nV]
        return V1, lin.guess_at(self._per_sample_delta(V1, V, ctx)), 1

    def _first_prediction(self, V, W, x_hat, d_hat, ctx) -> Prediction:
        """The prediction at the first iterate, from the warm trajectory W if there is one
        (and the LUs of the last sample's prediction, shifted by a sample)."""
        last = self._warm[2] if (W is not None and self._warm is not None) else None
        try:
            return self._predict(V, x_hat, d_hat, ctx, W, last, self.settings.substeps,
                                 self.options.carry_correction)
        except SolverError:
            if W is None:
                raise
            return self._predict(V, x_hat, d_hat, ctx, None)   # stale: start Newton afresh
