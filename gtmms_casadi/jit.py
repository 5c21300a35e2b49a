"""CasADi functions compiled by gcc, cached on disk across runs (opt-in: ``Simulator(jit=True)``).

A function is code-generated to C, hashed with the compiler flags, and compiled once into
``$GTMMS_JIT_CACHE`` (default ``~/.cache/gtmms_casadi``); a later run with the same model
loads the library instead of compiling.  A library is written under a temporary name and
renamed when complete, so a half-written file is never loaded; gcc runs with a memory cap.
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import subprocess
import tempfile
import time

import casadi as ca

from .errors import GTMMSError

#: gcc flags, memory cap for gcc, and where compiled libraries are kept (by hash of their C
#: source) across runs.
#: measured on the LKAB residual (78k instructions, 1.6 MB of C): 0.348 / 0.349 / 0.337 ms
#: per evaluation at -O1 / -O2 / -O3 -march=native -fno-math-errno, compile 33 / 47 / 60 s;
#: straight-line code of that size is bound by fetching its instructions, not by the
#: optimiser, so -O1 stays
JIT_FLAGS = ("-O1",)
JIT_MEMORY_BYTES = 6 << 30
JIT_CACHE_DIR = os.environ.get("GTMMS_JIT_CACHE") or os.path.join(
    os.path.expanduser("~"), ".cache", "gtmms_casadi")


def compiled_function(fn: ca.Function) -> tuple[ca.Function, dict]:
    """fn as a gcc-compiled library, cached by hash of its C source and the flags, and its
    record: path, compile_s (gcc time, s) and cached (compiled by an earlier run)."""
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, f"{fn.name()}.c")
        cg = ca.CodeGenerator(f"{fn.name()}.c", {"with_header": False})
        cg.add(fn)
        cg.generate(tmp + os.sep)
        with open(src) as f:
            code = f.read()
        key = hashlib.sha1((code + " ".join(JIT_FLAGS)).encode()).hexdigest()[:16]
        lib = os.path.join(JIT_CACHE_DIR, f"{fn.name()}_{key}.so")
        meta = lib[:-3] + ".json"
        if os.path.exists(lib) and os.path.exists(meta):
            with open(meta) as f:
                record = {**json.load(f), "path": lib, "cached": True}
        else:
            record = {"path": lib, "cached": False, "c_mb": len(code) / 1e6,
                      "compile_s": _gcc(src, lib, fn.name(), len(code))}
            with open(meta, "w") as f:
                json.dump({k: record[k] for k in ("compile_s", "c_mb")}, f)
    return ca.external(fn.name(), lib), record


def _gcc(src: str, lib: str, name: str, size: int) -> float:
    """Compile src into lib (written under a temporary name, then renamed, so that no
    half-written library is ever loaded); the compile time (s)."""
    os.makedirs(JIT_CACHE_DIR, exist_ok=True)
    part = f"{lib}.{os.getpid()}.tmp"
    t0 = time.perf_counter()
    try:
        r = subprocess.run(["gcc", "-shared", "-fPIC", *JIT_FLAGS, src, "-o", part],
                           capture_output=True, timeout=900, preexec_fn=_cap_memory)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise GTMMSError(f"jit: gcc did not compile {name}: {exc}") from exc
    if r.returncode != 0:
        last = (r.stderr.decode().strip().splitlines() or ["?"])[-1]
        raise GTMMSError(f"jit: gcc failed on {name} ({size / 1e6:.1f} MB of C, memory "
                         f"capped at {JIT_MEMORY_BYTES >> 30} GB): {last}")
    os.replace(part, lib)
    return time.perf_counter() - t0


def _cap_memory():
    resource.setrlimit(resource.RLIMIT_AS, (JIT_MEMORY_BYTES, JIT_MEMORY_BYTES))
