"""Input checks of the configuration, the survey, the DEM table and the CLI (review of
session 10, brief B): unit slips (fractions for %, um for mm), implausibly large numbers,
DEM CSV encoding and extra cells, a misspelt required key, optimise's options on a single
mill, a sweep's swings from too few scenarios."""

from __future__ import annotations

import copy
import re
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from estimation.survey import parse_survey, read_survey
from gtmms_casadi.config import load_config, parse_config
from gtmms_casadi.errors import ConfigError, InputError
from gtmms_casadi.sizes import retained_from_table

ROOT = Path(__file__).resolve().parent.parent
LKAB = ROOT / "examples" / "lkab_ka2.toml"
FEED_MM = [130.0, 100.0, 75.0, 50.0, 25.0, 12.5, 6.3, 2.0, 0.5, 0.1, 0.038]
FEED_PCT = [100.0, 83.2, 68.0, 51.2, 31.5, 19.4, 12.0, 5.4, 2.0, 0.66, 0.34]


def _raw() -> dict:
    return tomllib.loads(LKAB.read_text(encoding="utf-8"))


def _sieves():
    return parse_config(_raw(), str(LKAB)).sieves_mm


# ----------------------------------------------------------------- 1: fractions and um

SURVEY = """quantity,value,sigma
feed_rate_tph,453,

size_mm,product.magnetite,product.silicate
2.8,{a},96.5
1,{b},92.5
0.355,{c},85.5
"""


def test_survey_column_of_fractions_is_refused_naming_file_and_column():
    text = SURVEY.format(a=0.965, b=0.925, c=0.855)
    with pytest.raises(InputError, match=r"^frac\.csv: column 'product\.magnetite': every % "
                                         r"passing is <= 1 .*fractions"):
        parse_survey(text, "frac.csv")


def test_survey_file_of_fractions_names_the_file(tmp_path):
    p = tmp_path / "survey.csv"
    p.write_text(SURVEY.format(a=0.965, b=0.925, c=0.855), encoding="utf-8")
    with pytest.raises(InputError, match=r"survey\.csv: column 'product\.magnetite'.*"
                                         r"multiply the column by 100"):
        read_survey(p)


def test_reconcile_refuses_a_survey_of_fractions(tmp_path, capsys):
    from gtmms_casadi.cli import main

    p = tmp_path / "frac.csv"
    p.write_text(SURVEY.format(a=0.965, b=0.925, c=0.855), encoding="utf-8")
    assert main(["reconcile", str(LKAB), str(p)]) == 2
    assert "frac.csv: column 'product.magnetite'" in capsys.readouterr().err


def test_survey_in_percent_and_a_single_low_sieve_pass():
    s = parse_survey(SURVEY.format(a=96.5, b=92.5, c=85.5), "pct.csv")
    assert s.stream("product.magnetite").passing_percent[0] == 96.5
    # one sieve at <= 1 % is not a curve of fractions (a coarse stream at a fine sieve)
    one = "size_mm,product.magnetite\n0.045,0.8\n"
    assert parse_survey(one, "one.csv").stream("product.magnetite").passing_percent[0] == 0.8


def test_feed_table_in_fractions_suggests_fractions():
    pct = [v / 100.0 for v in FEED_PCT]
    with pytest.raises(InputError, match=r"only 1 % passes the top sieve.*every % passing "
                                         r"value is <= 1: were fractions"):
        retained_from_table(_sieves(), FEED_MM, pct, where="components.magnetite feed")


def test_feed_table_in_micrometres_suggests_um():
    um = [v * 1000.0 for v in FEED_MM]
    with pytest.raises(InputError, match=r"feed sizes look like um .*were um given for mm"):
        retained_from_table(_sieves(), um, FEED_PCT, where="components.magnetite feed")


def test_feed_table_above_the_grid_keeps_the_top_size_advice():
    # a real top-size problem (sizes 2x the grid's, percent): no unit hint
    with pytest.raises(InputError, match=r"passes the top sieve \(130\.0 mm\); raise "
                                         r"sizes\.top_mm to the feed top size$"):
        retained_from_table(_sieves(), [2 * v for v in FEED_MM], FEED_PCT)


def _fake_mill(sieves):
    return SimpleNamespace(components=["magnetite", "silicate"], is_circuit=False,
                           mill_names=[], layout=SimpleNamespace(K=6),
                           sizes=SimpleNamespace(sieves=np.asarray(sieves)))


def test_survey_in_micrometres_suggests_um():
    text = "size_mm,product.magnetite\n2800,96.5\n1000,92.5\n355,85.5\n45,50.1\n"
    s = parse_survey(text, "um.csv")
    with pytest.raises(InputError, match=r"um\.csv: product\.magnetite: size 2800 mm outside "
                                         r".*were um given for mm"):
        s.check_against(_fake_mill(_sieves()))


def test_survey_beyond_the_grid_in_mm_keeps_the_widen_advice():
    s = parse_survey("size_mm,product.magnetite\n300,96.5\n100,50\n", "mm.csv")
    with pytest.raises(InputError, match=r"widen \[sizes\]"):
        s.check_against(_fake_mill(_sieves()))


# ----------------------------------------------------------------- 2: plausibility bounds

def _with(raw: dict, key: str, value) -> dict:
    raw = copy.deepcopy(raw)
    node = raw
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return raw


REVIEWED = ["mill.diameter_m", "mill.length_m", "power.cone_length_m", "breakage.efficiency",
            "transport.rate_per_h", "components.magnetite.density_t_m3"]


@pytest.mark.parametrize("key", REVIEWED)
def test_huge_value_is_refused_with_key_range_and_value(key):
    from gtmms_casadi.config import PLAUSIBILITY_BOUNDS

    generic = re.sub(r"^components\.[a-z]+\.", "components.*.", key)
    high = PLAUSIBILITY_BOUNDS[generic][0]
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: must lie in [\[(]0, "
                                          rf"{high:g}\] .*plausibility bound.*got 1e\+300"):
        parse_config(_with(_raw(), key, 1e300), str(LKAB))


def test_every_bounded_key_still_reads_at_its_bound_and_the_examples_load():
    raw = _raw()
    # the bound itself is allowed (the limit is inclusive): diameter 20 m
    assert parse_config(_with(raw, "mill.diameter_m", 20.0), str(LKAB)).mill.diameter_m == 20.0
    for path in sorted((ROOT / "examples").glob("*.toml")):
        load_config(path)


def test_huge_integer_is_refused_not_an_overflow_error():
    with pytest.raises(ConfigError, match=r"^mill\.length_m: must be finite, got an integer"):
        parse_config(_with(_raw(), "mill.length_m", 10**400), str(LKAB))


def test_cli_exits_2_on_a_huge_transport_rate(tmp_path, capsys):
    from gtmms_casadi.cli import main

    text = LKAB.read_text(encoding="utf-8").replace("rate_per_h = 9.4", "rate_per_h = 1e300")
    p = tmp_path / "huge.toml"
    p.write_text(text, encoding="utf-8")
    assert main(["steady", str(p)]) == 2
    err = capsys.readouterr().err
    assert "transport.rate_per_h: must lie in (0, 10000] 1/h" in err
    assert "overflow" not in err


def test_docs_list_every_plausibility_bound():
    from gtmms_casadi.config import PLAUSIBILITY_BOUNDS

    doc = (ROOT / "docs" / "config.md").read_text(encoding="utf-8")
    missing = [k for k in PLAUSIBILITY_BOUNDS if f"`{k}`" not in doc]
    assert not missing, f"docs/config.md does not give the bound of {missing}"


# ----------------------------------------------------------------- 3: the DEM table CSV

DEM = "# a DEM table\nsize_mm,specific_energy_kwh_t\n130,0.3\n90.0,0.1132\n4,1.0\n"


def _dem_config(tmp_path, data: bytes) -> Path:
    (tmp_path / "dem.csv").write_bytes(data)
    text = LKAB.read_text(encoding="utf-8").replace('dem_table = "lkab_ka2"',
                                                    'dem_table = "dem.csv"')
    p = tmp_path / "mill.toml"
    p.write_text(text, encoding="utf-8")
    return p


def test_dem_table_with_a_byte_order_mark_is_read(tmp_path):
    cfg = load_config(_dem_config(tmp_path, b"\xef\xbb\xbf" + DEM.encode()))
    assert list(cfg.energy["table"].sizes_mm) == [130.0, 90.0, 4.0]


def test_dem_table_not_utf8_names_file_and_line(tmp_path):
    data = DEM.replace("a DEM", "a D\xe9M").encode("latin-1")
    with pytest.raises(ConfigError, match=r"^energy\.dem_table: .*dem\.csv: not UTF-8 text "
                                          r"\(byte 0xe9 at byte offset \d+ on line 1 "):
        load_config(_dem_config(tmp_path, data))


def test_dem_table_extra_cell_names_file_and_line(tmp_path):
    data = DEM.replace("90.0,0.1132", "90.0,0.1132,5").encode()
    with pytest.raises(ConfigError, match=r"^energy\.dem_table: .*dem\.csv: line 4: 3 cell"):
        load_config(_dem_config(tmp_path, data))


# ----------------------------------------------------------------- 4: a misspelt required key

def test_misspelt_required_key_says_did_you_mean():
    raw = _raw()
    raw["mill"]["diameter"] = raw["mill"].pop("diameter_m")
    with pytest.raises(ConfigError, match=r"^mill\.diameter_m: missing value; \[mill\] has "
                                          r"'diameter': did you mean 'diameter_m'"):
        parse_config(raw, str(LKAB))


def test_misspelt_optional_key_also_says_did_you_mean():
    raw = _raw()
    raw["mill"]["porosty"] = raw["mill"].pop("porosity")
    with pytest.raises(ConfigError, match=r"^mill\.porosty: unknown key \(allowed here: .*\); "
                                          r"did you mean 'porosity'\?$"):
        parse_config(raw, str(LKAB))


@pytest.mark.parametrize("table, key", [("discharge", "xg_mm"),       # xm_mm beside it
                                        ("feed", "rate_tph"),          # water_tph
                                        ("sizes", "top_mm"),           # bottom_mm
                                        ("discharge", "open_area_fraction")])
def test_missing_key_beside_a_sibling_key_gets_no_false_hint(table, key):
    raw = _raw()
    del raw[table][key]
    if table == "discharge":
        raw["discharge"]["pebble_port_fraction"] = 0.0   # a sibling close to open_area_...
    with pytest.raises(ConfigError, match=rf"^{table}\.{key}: missing value$"):
        parse_config(raw, str(LKAB))


def test_a_substituted_letter_is_still_a_misspelling():
    raw = _raw()
    raw["mill"]["diametar_m"] = raw["mill"].pop("diameter_m")
    with pytest.raises(ConfigError, match=r"\[mill\] has 'diametar_m': did you mean "
                                          r"'diameter_m'"):
        parse_config(raw, str(LKAB))


# ----------------------------------------------------------------- 5: gtmms optimise options

def test_optimise_crusher_setting_on_a_single_mill(capsys):
    from gtmms_casadi.cli import main

    assert main(["optimise", str(LKAB), "--crusher-setting", "10:20"]) == 2
    err = capsys.readouterr().err
    assert "--crusher-setting" in err and "has no crusher: it is a single mill" in err
    assert "0 crushers" not in err


def test_optimise_negative_p80_names_the_option():
    from gtmms_casadi.cli import build_parser
    from ocp.cli import spec_from_args

    args = build_parser().parse_args(["optimise", str(LKAB), "--p80-max", "-1"])
    with pytest.raises(InputError, match=r"^--p80-max: product size \(mm\) must be"):
        spec_from_args(args)


# ----------------------------------------------------------------- 6: a sweep's swings

def _sweep(n: int, keys=("a", "b", "c")):
    rng = np.random.default_rng(3)   # a Latin hypercube: each key's n strata once
    unit = np.column_stack([(rng.permutation(n) + 0.5) / n for _ in keys])
    y = 2.0 * unit[:, 0] + 1.0 * unit[:, 1]          # c has no effect
    cols = {"scenario": np.arange(n), "status": np.array(["ok"] * n, dtype=object), "y": y}
    problem = {"num_vars": len(keys), "names": list(keys), "bounds": [[0.0, 1.0]] * len(keys)}
    spec = SimpleNamespace(varied=[SimpleNamespace(name=k) for k in keys], sampling="lhs",
                           scenarios=n, seed=1, salib_problem=lambda: problem)
    return cols, spec, unit


def test_sweep_of_two_scenarios_gives_no_identical_swings():
    from gtmms_casadi.sweep.analysis import _swing_words, sensitivities

    cols, spec, unit = _sweep(2)
    sens, _ = sensitivities(cols, spec, unit, "y")
    assert all(np.isnan(s.swing_low) and np.isnan(s.swing_high) for s in sens)
    assert all("not separable" in _swing_words(s) for s in sens)


def test_sweep_of_enough_scenarios_separates_the_keys():
    from gtmms_casadi.sweep.analysis import sensitivities

    cols, spec, unit = _sweep(200)
    sens = {s.name: s for s in sensitivities(cols, spec, unit, "y")[0]}
    width = {k: s.swing_high - s.swing_low for k, s in sens.items()}
    assert width["a"] > width["b"] > abs(width["c"])


def test_keys_with_the_same_scenarios_at_their_ends_are_not_separated():
    from gtmms_casadi.sweep.analysis import sensitivities

    cols, spec, unit = _sweep(20)
    unit[:, 1] = unit[:, 0]          # b moves with a: no swing can tell them apart
    sens = {s.name: s for s in sensitivities(cols, spec, unit, "y")[0]}
    assert np.isnan(sens["a"].swing_low) and "same scenarios at its ends as b" in \
        sens["a"].swing_note
    assert np.isnan(sens["b"].swing_high) and np.isfinite(sens["c"].swing_high)
