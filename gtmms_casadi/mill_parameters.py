"""The model's parameters: the config values that calibration, sensitivities and sweeps vary,
registered as CasADi symbols named by their key path, and the appearance functions on them.

A mixin of :class:`gtmms_casadi.gtmms_mill_model.GtmmsMillModel` (reading its configuration, layout and
symbols).
"""

from __future__ import annotations

from types import SimpleNamespace

from .appearance import make_appearance
from .errors import ConfigError, InputError


class MillParameters:
    """The model's parameters: the config values that calibration, sensitivities and sweeps vary, (module docstring)."""

    def _register_parameters(self) -> SimpleNamespace:
        """Register the model parameters (CasADi symbols named by config key path)."""
        cfg, P = self.config, self.parameters
        par = SimpleNamespace(efficiency=None, xm=None, xg=None, flow_scale=None)
        br, en, tr, dc = cfg.breakage, cfg.energy, cfg.transport, cfg.discharge
        if br["rate"] == "energy":
            par.efficiency = P.add("breakage.efficiency", br["efficiency"], "-",
                                   "fraction of absorbed energy spent in breakage events",
                                   lower=1e-6)
        par.e_scale = P.add("energy.scale", en["scale"], "-", "multiplier of the DEM energies",
                            lower=1e-6)
        par.turning = P.add("energy.fine_tail_turning_mm", en["fine_tail_turning_mm"], "mm",
                            "turning point of the fine energy tail", lower=1e-3)
        par.tail_q = P.add("energy.fine_tail_exponent", en["fine_tail_exponent"], "-",
                           "exponent of the fine energy tail", lower=0.0, upper=10.0)
        par.k_t = P.add("transport.rate_per_h", tr["rate_per_h"], "1/h",
                        "specific rate of passage through the mill body at the reference hold-up",
                        lower=1e-6)
        par.alpha = P.add("transport.exponent", tr["exponent"], "-",
                          "hold-up exponent of the rate of passage", lower=0.0, upper=5.0)
        par.classification = {}
        for c in self.components:
            cc = cfg.classification[c]
            par.classification[c] = (
                P.add(f"transport.{c}.transition_mm", cc.transition_mm, "mm",
                      f"transition size of the internal classification of {c}", lower=1e-3),
                P.add(f"transport.{c}.bypass", cc.bypass, "-",
                      f"passage ratio above the transition size ({c})", lower=0.0, upper=1.0),
            )
        if dc["kind"] == "grate":
            par.xm = P.add("discharge.xm_mm", dc["xm_mm"], "mm", "grate fine size x_m", lower=1e-3)
            par.xg = P.add("discharge.xg_mm", dc["xg_mm"], "mm", "grate aperture x_g", lower=1e-3)
            par.flow_scale = P.add("discharge.flow_scale", dc["flow_scale"], "-",
                                   "multiplier of the Morrell-Stephenson slurry discharge",
                                   lower=1e-6)
        self.appearance = {}
        for c in self.components:
            try:
                self.appearance[c] = self._make_appearance(c, cfg.appearance[c])
            except ConfigError:
                raise
            except InputError as exc:  # name the key path of the user's mistake
                raise ConfigError(f"appearance.{c}", str(exc)) from None
        return par

    def _make_appearance(self, c: str, ac):
        """The appearance function of component c, its parameters registered as symbols."""
        P, opts = self.parameters, ac.options
        if ac.kind == "four_d":
            return make_appearance(
                "four_d", parameters=opts["parameters"].removeprefix("table1:"),
                x_top_mm=P.add(f"appearance.{c}.x_top_mm", opts["x_top_mm"], "mm",
                               f"4D normaliser X_top of {c}", lower=1e-3),
                e_top_kwh_t=P.add(f"appearance.{c}.e_top_kwh_t", opts["e_top_kwh_t"], "kWh/t",
                                  f"4D normaliser E_top of {c}", lower=1e-6),
                above_top=opts["above_top"], below_fit=opts["below_fit"],
                fit_bottom_mm=opts["fit_bottom_mm"],
                above_top_blend_ln=opts["above_top_blend_ln"],
                below_fit_blend_ln=opts["below_fit_blend_ln"], checked=False)
        if ac.kind == "jk_t10":
            reference = None if opts["reference_size_mm"] is None else P.add(
                f"appearance.{c}.reference_size_mm", opts["reference_size_mm"], "mm",
                f"reference size of the JK A, b of {c} (size effect)", lower=1e-3)
            return make_appearance(
                "jk_t10", A=P.add(f"appearance.{c}.A", opts["A"], "%", f"JK A of {c}",
                                  lower=1e-3, upper=100.0),
                b=P.add(f"appearance.{c}.b", opts["b"], "t/kWh", f"JK b of {c}", lower=1e-6),
                progeny=opts["progeny"], reference_size_mm=reference,
                threshold_kwh_t=P.add(f"appearance.{c}.threshold_kwh_t", opts["threshold_kwh_t"],
                                      "kWh/t", f"breakage threshold energy of {c}", lower=0.0),
                checked=False)
        return make_appearance("matrix", b=opts["matrix"])
