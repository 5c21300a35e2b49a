"""The circuit's dae_jacobian from its mills' own chain-rule blocks (issue 24 items 3, 5):
d xdot / dz of each GTMMS mill is its model's (the chain rule through its rate scalars),
placed in its lifted block's columns; equal to AD over the whole circuit, same sparsity,
a smaller graph."""

from __future__ import annotations

from pathlib import Path

import pytest

from gtmms_casadi.config import load_config
from gtmms_casadi.mill import MillModel
from jacobian_checks import assert_same_jacobian

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.mark.parametrize("name, ratio", [("sabc_circuit.toml", 0.8),
                                         ("lkab_ag_pebble_circuit.toml", 0.8),
                                         ("lkab_ka2_circuit.toml", 0.8),
                                         ("ball_mill_cyclone.toml", 0.8)])
def test_circuit_jacobian_equals_ad(name, ratio):
    """Every output equals the AD form's (:meth:`CircuitJacobian._ad_dae_jacobian`) to 1e-12
    of each row's largest entry, with the same sparsity, at states and lifted variables
    perturbed about the steady state; the graph is smaller (before: the AD form itself)."""
    model = MillModel(load_config(EXAMPLES / name))
    system = model.system
    ad, chain = system._ad_dae_jacobian(), system.dae_jacobian
    for k in range(4):
        assert chain.sparsity_out(k) == ad.sparsity_out(k), (name, chain.name_out(k))
    assert chain.n_instructions() < ratio * ad.n_instructions()
    assert_same_jacobian(model, ad, chain, seed=5, spread=0.2, draws=2)
