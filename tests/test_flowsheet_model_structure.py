"""No class longer than about 200 lines, no function longer than about 90 (issue 22, item 2):
the test fails on a class over 220 lines or a function over 100 in gtmms_casadi/, estimation/
and ocp/, except the known offenders named below (each a class of a module owned elsewhere at
the time of writing, to be split; the list may only shrink)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("gtmms_casadi", "estimation", "ocp")
MAX_CLASS_LINES = 220
MAX_FUNCTION_LINES = 100

#: "module:Class" -> its length (lines) when the test was written: known offenders, named so
#: that they can be seen (and split); a listed one that grew fails too.
KNOWN_LONG_CLASSES = {
    "gtmms_casadi/sensitivity.py:SensitivityEngine": 362,
    "gtmms_casadi/simulation.py:Simulator": 249,
    "gtmms_casadi/steady_state.py:SteadyStateSolver": 361,
    "gtmms_casadi/steady_state_diagnosis.py:SteadyStateDiagnosis": 261,
    "estimation/calibration.py:Calibration": 480,
    "estimation/kalman.py:ExtendedKalmanFilter": 223,
    "estimation/mhe.py:MovingHorizonEstimator": 562,
    "estimation/network.py:_Problem": 275,
    "estimation/network.py:Reconciler": 245,
    "ocp/closed_loop.py:ClosedLoop": 604,
    "ocp/condensed.py:CondensedMPC": 715,
    "ocp/mpc.py:FeedRateMPC": 415,
    "ocp/multistage.py:MultiStageMPC": 329,
    "ocp/optimise.py:ThroughputOptimiser": 645,
}
#: "module:function" -> its length: none when the test was written.
KNOWN_LONG_FUNCTIONS: dict[str, int] = {}
#: slack on a known offender's recorded length (the other helpers edit them at the same time)
GROWTH_SLACK = 40


def _lengths(source: str, path: str) -> tuple[dict, dict]:
    """("path:Class" -> lines, "path:function" -> lines) of every class and function (methods
    and nested functions included, by their own name)."""
    classes, functions = {}, {}
    for node in ast.walk(ast.parse(source)):
        length = getattr(node, "end_lineno", 0) - getattr(node, "lineno", 0) + 1
        if isinstance(node, ast.ClassDef):
            classes[f"{path}:{node.name}"] = max(length, classes.get(f"{path}:{node.name}", 0))
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            key = f"{path}:{node.name}"
            functions[key] = max(length, functions.get(key, 0))
    return classes, functions


def _too_long(lengths: dict, limit: int, known: dict) -> list[str]:
    return sorted(f"{k} ({n} lines)" for k, n in lengths.items()
                  if n > limit and (k not in known or n > known[k] + GROWTH_SLACK))


def _all_lengths() -> tuple[dict, dict]:
    classes, functions = {}, {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            c, f = _lengths(path.read_text(), str(path.relative_to(ROOT)))
            classes.update(c)
            functions.update(f)
    return classes, functions


def test_no_class_or_function_too_long():
    classes, functions = _all_lengths()
    long_classes = _too_long(classes, MAX_CLASS_LINES, KNOWN_LONG_CLASSES)
    long_functions = _too_long(functions, MAX_FUNCTION_LINES, KNOWN_LONG_FUNCTIONS)
    assert not long_classes, f"classes over {MAX_CLASS_LINES} lines: {long_classes}"
    assert not long_functions, f"functions over {MAX_FUNCTION_LINES} lines: {long_functions}"


def test_the_model_classes_are_within_the_limits():
    # the classes of the model (issue 22): each about 200 lines at most, none excepted
    classes, _ = _all_lengths()
    for name in ("gtmms_casadi/flowsheet_model.py:FlowsheetModel",
                 "gtmms_casadi/circuit_system.py:CircuitSystem",
                 "gtmms_casadi/gtmms_mill_model.py:GtmmsMillModel",
                 "gtmms_casadi/mill_units.py:GtmmsMillUnit"):
        assert classes[name] <= 200, (name, classes[name])


def test_the_length_check_fails_on_a_long_class_and_function():
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    source = f"def f():\n{body}\n\nclass A:\n" + "\n".join(
        f"    def m{i}(self):\n        return {i}\n" for i in range(80))
    classes, functions = _lengths(source, "m.py")
    assert _too_long(functions, MAX_FUNCTION_LINES, {}) == ["m.py:f (101 lines)"]
    assert _too_long(classes, MAX_CLASS_LINES, {}) == ["m.py:A (240 lines)"]
    # a known offender passes, until it grows
    assert _too_long(classes, MAX_CLASS_LINES, {"m.py:A": 240}) == []
    assert _too_long(classes, MAX_CLASS_LINES, {"m.py:A": 240 - GROWTH_SLACK - 1}) != []
