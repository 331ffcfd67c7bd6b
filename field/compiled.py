"""CasADi functions compiled to C: batch kernels (ctypes) and drop-in externals.

Two uses. The pair encoding's features and their first and second derivatives are a few hundred
scalar operations per sample: numpy pays per operation (the jets: about 1.8 ms a batch whatever its
size up to a hundred samples), CasADi's SX virtual machine per instruction (about 17 us a sample);
the same function as C, called in a loop over the batch (:func:`batch_function`), costs well under a
microsecond a sample. And the NLP's analytic Lagrangian Hessian, which IPOPT evaluates every
iteration, runs 3.7x faster as C than in the SX machine (:func:`compiled_function`, a
``casadi.external`` with the same inputs and outputs).

The C is written by CasADi's code generator, compiled once with the system C compiler and kept in
the user cache (``compiled/<name>-<key>.so`` beside the map fields, ``field.cache``), the key a hash
of the function's serialised form, the CasADi version and the compiler flags: the next process, and
every later plan, loads it in milliseconds. The compiled code computes what the SX function computes
(the same expression graph; tests compare them to 1e-12). Nothing depends on it: without a C
compiler, with ``$DNFOMP_NLP_COMPILE=0``, or when a compile fails, the functions here return None and
callers keep their numpy or SX path (with one :class:`CompileWarning` per process saying why).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import casadi as ca
import numpy as np

#: set to 0 to never compile (every caller then uses its numpy / SX path)
COMPILE_ENV = "DNFOMP_NLP_COMPILE"
#: compiler flags (part of the cache key). -O1: the pair encoding's derivatives compile in 0.3 s, the
#: analytic Hessian of N = 100 poses (81k SX instructions) in 10 s and runs in 0.18 ms; -O0 took 4 s
#: for 0.30 ms, -Os 15 s for 0.19 ms (SX machine: 0.70 ms)
CFLAGS = ("-O1", "-shared", "-fPIC")
FORMAT = "field.compiled/1"

# the loop the generated function runs in: one call per batch, samples side by side in each array
_DRIVER = r"""
#include <stdlib.h>
/* appended to the generated file: casadi_int and {name} are defined above */
int {name}_batch(const double* x, long long n, long long n_in, int n_out, double** out,
                 const long long* out_size) {{
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  {name}_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const double** arg = malloc(sizeof(double*) * (sz_arg > 1 ? sz_arg : 1));
  double** res = malloc(sizeof(double*) * (sz_res > n_out ? sz_res : n_out));
  casadi_int* iw = malloc(sizeof(casadi_int) * (sz_iw > 1 ? sz_iw : 1));
  double* w = malloc(sizeof(double) * (sz_w > 1 ? sz_w : 1));
  int flag = 0;
  for (casadi_int j = 0; j < sz_arg; ++j) arg[j] = 0;
  for (casadi_int j = 0; j < sz_res; ++j) res[j] = 0;
  for (long long i = 0; i < n && !flag; ++i) {{
    arg[0] = x + i * n_in;
    for (int o = 0; o < n_out; ++o) res[o] = out[o] + i * out_size[o];
    flag = {name}(arg, res, iw, w, 0);
  }}
  free(arg); free(res); free(iw); free(w);
  return flag;
}}
"""


class CompileWarning(UserWarning):
    """A function could not be compiled; its callers use their slower path."""


_WARNED: set[str] = set()


def _warn_once(why: str) -> None:
    if why not in _WARNED:
        _WARNED.add(why)
        warnings.warn(f"compiled kernels unavailable ({why}); using the numpy/SX path", CompileWarning,
                      stacklevel=3)


def enabled() -> bool:
    """Compiled code is allowed ($DNFOMP_NLP_COMPILE is not 0) and a C compiler is on the PATH.

    Read at every use (the kernels check it per call), so a process can switch between the compiled
    and the numpy/SX paths by setting the variable (``scripts/bench_compiled.py`` does, for A/B)."""
    if os.environ.get(COMPILE_ENV, "1").strip().lower() in ("0", "false", "no", "off"):
        return False
    return _compiler(os.environ.get("CC", "cc")) is not None


@functools.lru_cache(maxsize=4)
def _compiler(name: str) -> str | None:
    return shutil.which(name) or shutil.which("gcc")


def _compile(source: str, so: Path) -> None:
    """Compile C ``source`` to the shared library ``so`` (atomically: a crash leaves no half file)."""
    so.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=so.parent) as tmp:
        src, out = Path(tmp) / "kernel.c", Path(tmp) / "kernel.so"
        src.write_text(source)
        done = subprocess.run(
            [_compiler(os.environ.get("CC", "cc")), *CFLAGS, "-o", str(out), str(src), "-lm"],
            capture_output=True,
            text=True,
        )
        if done.returncode != 0:
            raise RuntimeError(done.stderr.strip().splitlines()[-1] if done.stderr.strip() else "cc failed")
        os.replace(out, so)


def _generated(fn: ca.Function, driver: bool = True) -> str:
    """CasADi's C for ``fn`` (with the batch driver appended)."""
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("kernel.c", {"with_header": False, "casadi_int": "long long int"})
        gen.add(fn)
        gen.generate(str(Path(tmp)) + os.sep)
        text = (Path(tmp) / "kernel.c").read_text()
    return text + _DRIVER.format(name=fn.name()) if driver else text


def _shared_object(name: str, source: Callable[[], str], key: str) -> tuple[Path | None, float]:
    """The path of the shared library ``name``-``key`` in the cache, compiled from ``source()`` if it is
    not there yet, and the seconds that compile took (0 when it was there); (None, s) when compiling
    is off or fails (with one CompileWarning)."""
    if not enabled():
        _warn_once("no C compiler, or $DNFOMP_NLP_COMPILE=0")
        return None, 0.0
    from field.cache import default_cache_dir  # field.cache imports the encodings, which use this

    so = default_cache_dir() / "compiled" / f"{name}-{key}.so"
    t0 = time.perf_counter()
    if so.exists():
        return so, 0.0
    try:
        _compile(source(), so)
    except (OSError, RuntimeError, subprocess.SubprocessError) as err:
        _warn_once(f"{type(err).__name__}: {err}")
        return None, time.perf_counter() - t0
    return so, time.perf_counter() - t0


def library(name: str, source: Callable[[], str], key: str) -> ctypes.CDLL | None:
    """The shared library ``name``-``key`` from the cache, compiled from ``source()`` the first time;
    None (with one CompileWarning) when compiling is off or fails."""
    so, _ = _shared_object(name, source, key)
    try:
        return None if so is None else ctypes.CDLL(str(so))
    except OSError as err:
        _warn_once(f"{type(err).__name__}: {err}")
        return None


def compiled_function(fn: ca.Function) -> tuple[ca.Function | None, float]:
    """``fn`` as a CasADi external of its generated C (same inputs, outputs and numbers; no
    derivatives: use it where CasADi only evaluates), and the seconds a first-time compile took;
    (None, s) where nothing can be compiled (see the module docstring)."""
    key = source_key(fn.serialize())
    so, seconds = _shared_object(fn.name(), lambda: _generated(fn, driver=False), key)
    if so is None:
        return None, seconds
    try:
        return ca.external(fn.name(), str(so)), seconds
    except RuntimeError as err:
        _warn_once(f"{type(err).__name__}: {err}")
        return None, seconds


def source_key(*parts: str) -> str:
    """A cache key of the given texts with the format, CasADi version and compiler flags."""
    h = hashlib.sha256()
    for part in (FORMAT, ca.__version__, " ".join(CFLAGS), *parts):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def batch_function(fn: ca.Function) -> Callable[[np.ndarray], list[np.ndarray]] | None:
    """``fn`` (one dense input, dense outputs) as a compiled batch evaluator, or None (see module).

    The evaluator maps ``x`` (n, n_in) float64 to a list of arrays, output o of shape
    (n, size1_o * size2_o) holding each sample's output in CasADi's column-major order.
    """
    if fn.n_in() != 1 or not all(fn.sparsity_out(o).is_dense() for o in range(fn.n_out())):
        raise ValueError("batch_function needs one input and dense outputs")
    lib = library(fn.name(), lambda: _generated(fn), source_key(fn.serialize()))
    if lib is None:
        return None
    call = getattr(lib, f"{fn.name()}_batch")
    call.restype = ctypes.c_int
    n_in = fn.numel_in(0)
    sizes = [fn.numel_out(o) for o in range(fn.n_out())]
    size_arr = (ctypes.c_longlong * len(sizes))(*sizes)
    ptr = ctypes.POINTER(ctypes.c_double)

    def evaluate(x: np.ndarray) -> list[np.ndarray]:
        x = np.ascontiguousarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != n_in:
            raise ValueError(f"inputs must have shape (n, {n_in}), got {x.shape}")
        n = x.shape[0]
        outs = [np.empty((n, s)) for s in sizes]
        out_ptrs = (ptr * len(outs))(*(o.ctypes.data_as(ptr) for o in outs))
        flag = call(x.ctypes.data_as(ptr), ctypes.c_longlong(n), ctypes.c_longlong(n_in),
                    ctypes.c_int(len(outs)), out_ptrs, size_arr)
        if flag:
            raise RuntimeError(f"compiled {fn.name()} returned {flag}")
        return outs

    evaluate.library = lib  # keeps the library loaded as long as the evaluator lives
    return evaluate


__all__ = [
    "CFLAGS", "COMPILE_ENV", "CompileWarning", "batch_function", "compiled_function", "enabled", "library",
    "source_key",
]
