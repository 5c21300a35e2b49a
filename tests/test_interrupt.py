"""Ctrl-C: exit code 130 and ``gtmms: interrupted``, no traceback, no CasADi or Dask noise,
no output file half-written; never a failed solve.

CasADi catches the KeyboardInterrupt Python raises in its callbacks: an integrator then
fails (``IDA_RES_FAIL``, ``NONE``), IPOPT returns ``NonIpopt_Exception_Thrown``; the
in-process tests below check that :func:`gtmms_casadi.interrupt.interruptible` turns both
back into KeyboardInterrupt.

The tests assert the outcome, never a time: a loaded machine (CI, the full suite on 2 cores)
makes every step slower.  They wait for the child's own progress (a line on stderr, rows in
the results file) rather than sleeping, bound each wait by minutes only to catch a hang, and
print the seconds from SIGINT to exit (``pytest -s`` shows them)."""

import json
import logging
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import casadi as ca
import pytest
from reference_configs import small_mill
from test_mpc import SMALL_SCENARIO

from estimation.toml_writer import dump_toml
from gtmms_casadi.interrupt import interruptible

ROOT = Path(__file__).resolve().parents[1]
#: Seconds a child may take to show progress, or to exit after SIGINT, before the test calls
#: it a hang (generous: only a hang, never a slow machine, should reach it).
HANG_S = 300.0


class _Child:
    """``python -m gtmms_casadi ARGS`` in its own session (process group), stderr collected."""

    def __init__(self, args):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
        # the child starts with SIGINT at its default even if pytest runs with it ignored (an
        # ignored signal is inherited across exec)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gtmms_casadi", *args], cwd=ROOT, env=env,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
        self.err = bytearray()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self):
        while chunk := os.read(self.proc.stderr.fileno(), 4096):
            self.err.extend(chunk)

    def wait_for(self, done, what: str) -> None:
        """Poll ``done()`` until true; the child must still run (it is computing)."""
        deadline = time.monotonic() + HANG_S
        while not done():
            assert self.proc.poll() is None, f"ended before {what}: {self.err.decode()}"
            assert time.monotonic() < deadline, f"no {what} in {HANG_S:g} s: {self.err.decode()}"
            time.sleep(0.05)

    def interrupt(self, group: bool = False) -> tuple[int, float, str]:
        """SIGINT to the child (``group``: to its whole process group, as a terminal's
        Ctrl-C does): (exit code, seconds to exit, stderr)."""
        try:
            assert self.proc.poll() is None, f"finished before the interrupt: {self.err.decode()}"
            t0 = time.monotonic()
            if group:
                os.killpg(self.proc.pid, signal.SIGINT)
            else:
                self.proc.send_signal(signal.SIGINT)
            rc = self.proc.wait(timeout=HANG_S)
            took = time.monotonic() - t0
        finally:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.reader.join(5)
        print(f"\n{' '.join(self.proc.args[3:5])}: exit {rc} {took:.1f} s after SIGINT")
        return rc, took, self.err.decode()


def _interrupted_command(args, ready: str):
    """Run the command, wait until stderr matches ``ready`` (the command is computing), send
    SIGINT: (exit code, seconds to exit, stderr)."""
    child = _Child(args)
    child.wait_for(lambda: re.search(ready.encode(), bytes(child.err)), repr(ready))
    return child.interrupt()


def _assert_clean_interrupt(rc, err, out: Path | None):
    assert rc == 130, err
    lines = [ln for ln in err.replace("\r", "\n").split("\n") if ln.strip()]
    assert lines[-1] == "gtmms: interrupted", err
    assert "Traceback" not in err
    assert "KeyboardInterrupt" not in err      # CasADi's own "res failed: KeyboardInterrupt"
    assert "solver error" not in err           # not reported as a failed solve
    if out is not None:
        assert not out.exists()                # nothing half-written


def test_ctrl_c_during_simulate(tmp_path):
    out = tmp_path / "sim.json"
    # 100,001 output times: IDAS's one call lasts ~12 s unloaded; SIGINT as soon as it runs
    rc, _, err = _interrupted_command(
        ["simulate", "examples/lkab_ka2.toml", "--hours", "48", "--points", "100001",
         "--json", str(out)], ready=r"simulate:")
    _assert_clean_interrupt(rc, err, out)


def test_ctrl_c_during_the_closed_loop(tmp_path):
    config = tmp_path / "small.toml"
    config.write_text(dump_toml(small_mill()))
    scenario = tmp_path / "scenario.json"
    # 1200 samples, 20 s or more: the loop still runs when its first progress line arrives,
    # however late the pipe delivers it (20 h ran out in 4.4 s once)
    scenario.write_text(json.dumps({**SMALL_SCENARIO, "hours": 100.0}))
    out = tmp_path / "mpc.json"
    rc, _, err = _interrupted_command(
        ["mpc", str(config), "--scenario", str(scenario), "--json", str(out)],
        ready=r"mpc: |closed loop MPC")
    _assert_clean_interrupt(rc, err, out)


def _rows(path: Path) -> int:
    import pyarrow.csv as pcsv

    try:
        return pcsv.read_csv(path).num_rows
    except (OSError, ValueError):       # not written yet (it appears by a rename: never torn)
        return 0


def test_ctrl_c_to_the_process_group_during_a_sweep(tmp_path):
    """A terminal's Ctrl-C reaches the Dask workers too: they stop quietly (no worker
    tracebacks), the driver says "interrupted" and exits 130, the results stay readable."""
    config = tmp_path / "small.toml"
    config.write_text(dump_toml(small_mill()))
    sweep = tmp_path / "sweep.toml"
    sweep.write_text(dump_toml({
        "sweep": {"sampling": "lhs", "seed": 3, "scenarios": 4000}, "job": {"kind": "steady"},
        "vary": [{"key": "feed.blend.hard", "distribution": "uniform", "low": 0.1,
                  "high": 0.3}]}))
    out = tmp_path / "results.csv"
    child = _Child(["sweep", str(config), str(sweep), "--out", str(out), "--workers", "2",
                    "--chunk", "4"])
    child.wait_for(lambda: _rows(out) > 0, "rows in the results")
    rc, _, err = child.interrupt(group=True)
    _assert_clean_interrupt(rc, err, None)
    assert "Dask Worker process" not in err
    assert 0 < _rows(out) < 4000



class _Records(logging.Handler):
    def __init__(self):
        super().__init__()
        self.records = []

    def emit(self, record):
        self.records.append(record)


def _interrupt_sync_before_its_coroutine_starts(monkeypatch) -> list[logging.LogRecord]:
    """Ctrl-C inside ``distributed.utils.sync`` before its coroutine has run (what the
    sweep test above meets now and then under load), made certain: the event loop is held
    busy until the wait has raised, so ``sync``'s coroutine and then its ``cancel`` run in
    that order.  Returns what the event loop logged to ``tornado.application``."""
    import distributed.utils as du

    class InterruptedEvent(threading.Event):
        def wait(self, timeout=None):
            raise KeyboardInterrupt

    seen = _Records()
    log = logging.getLogger("tornado.application")
    log.addHandler(seen)
    runner = du.LoopRunner(asynchronous=False)
    runner.start()
    try:
        async def work():
            return 1

        released = threading.Event()
        runner.loop.add_callback(lambda: released.wait(HANG_S))
        with monkeypatch.context() as m:
            m.setattr(du.threading, "Event", InterruptedEvent)
            with pytest.raises(KeyboardInterrupt):
                du.sync(runner.loop, work)
        released.set()
        time.sleep(0.5)                 # the loop thread runs the scheduled cancel
    finally:
        runner.stop()
        log.removeHandler(seen)
    return seen.records


def test_dask_sync_cancel_race_leaves_no_traceback(monkeypatch):
    """distributed's ``sync`` schedules a ``cancel`` that reads ``future`` before it is
    assigned when the interrupt comes first; the loop logs that NameError after the
    driver's "interrupted".  The sweep's client drops exactly that record."""
    from gtmms_casadi.sweep.dispatch import _drop_sync_cancel_race

    log = logging.getLogger("tornado.application")
    log.removeFilter(_drop_sync_cancel_race)
    unfiltered = _interrupt_sync_before_its_coroutine_starts(monkeypatch)
    if not any(isinstance(r.exc_info and r.exc_info[1], NameError) for r in unfiltered):
        pytest.skip("this distributed has no sync/cancel race to filter")
    log.addFilter(_drop_sync_cancel_race)
    try:
        assert _interrupt_sync_before_its_coroutine_starts(monkeypatch) == []
        other = logging.LogRecord("tornado.application", logging.ERROR, __file__, 1,
                                  "Exception in callback", None, (NameError, NameError("x"),
                                                                  None))
        assert _drop_sync_cancel_race(other)          # any other error still shows
    finally:
        log.removeFilter(_drop_sync_cancel_race)

# ---------------------------------------------------------------- in-process, per solver
def _sigint_after(seconds: float) -> threading.Timer:
    timer = threading.Timer(seconds, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    return timer


def _long_integrator():
    """An oscillator over 1e6 time units at 1e-13: minutes of IDAS steps."""
    x, z = ca.SX.sym("x", 2), ca.SX.sym("z")
    dae = {"x": x, "z": z, "ode": ca.vertcat(x[1], -z), "alg": z - x[0]}
    return ca.integrator("osc", "idas", dae, 0.0, 1e6,
                         {"abstol": 1e-13, "reltol": 1e-13, "max_num_steps": 10**9})


def test_interrupted_integrator_is_a_keyboard_interrupt(capsys):
    f = _long_integrator()
    timer = _sigint_after(0.3)
    t0 = time.monotonic()
    try:
        with pytest.raises(KeyboardInterrupt, match="oscillator"):
            with interruptible("the oscillator"):
                try:
                    f(x0=[1.0, 0.0])
                except RuntimeError:       # what CasADi raises: IDASolve returned ...
                    pass                   # a fallback would go on here: it must not
    finally:
        timer.cancel()
    print(f"\nintegrator: KeyboardInterrupt {time.monotonic() - t0 - 0.3:.2f} s after SIGINT")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler   # restored
    assert "KeyboardInterrupt" not in capsys.readouterr().err   # CasADi's noise dropped


def test_interrupted_ipopt_is_a_keyboard_interrupt_not_a_failed_solve():
    from ocp.mpc import _ipopt

    n = 20000
    x = ca.SX.sym("x", n)
    f = ca.sum1(100 * (x[1:] - x[:-1] ** 2) ** 2 + (1 - x[:-1]) ** 2)
    solver = ca.nlpsol("rosenbrock", "ipopt", {"x": x, "f": f},
                       {"ipopt.max_iter": 100000, "ipopt.tol": 1e-30, "ipopt.print_level": 0,
                        "print_time": False, "ipopt.sb": "yes"})
    timer = _sigint_after(0.5)
    try:
        with pytest.raises(KeyboardInterrupt):
            _ipopt(solver, x0=[-1.2] * n)    # IPOPT alone would return a status
    finally:
        timer.cancel()
    assert solver.stats()["return_status"] == "NonIpopt_Exception_Thrown"


def test_uninterrupted_block_passes_its_stderr_through(capsys):
    with interruptible("nothing"):
        print("a CasADi warning", file=sys.stderr)
    assert capsys.readouterr().err == "a CasADi warning\n"
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
