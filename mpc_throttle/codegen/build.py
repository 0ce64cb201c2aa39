"""Compile generated C with gcc into a shared library and load it with ctypes.

The same commands work on the Pi (Raspberry Pi OS ships gcc): ``-O2`` is used by default;
add ``-mcpu=cortex-a53`` there for a Pi 3 B+.  No Python extension build step (that is what makes
OSQP's own ``compile=True`` clone pybind11 from the internet) is needed.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from collections.abc import Sequence

import numpy as np

__all__ = ["CodegenError", "compile_shared", "load_library", "as_double_ptr", "gcc_available", "c_array"]


class CodegenError(RuntimeError):
    """Generating, compiling or loading C failed (the message has the compiler output)."""


def gcc_available(cc: str = "gcc") -> bool:
    return shutil.which(cc) is not None


def compile_shared(sources: Sequence[str | os.PathLike[str]], output: str | os.PathLike[str], *,
                   include_dirs: Sequence[str | os.PathLike[str]] = (), cflags: Sequence[str] = ("-O2",),
                   cc: str = "gcc") -> str:
    """``cc -shared -fPIC cflags -I… sources -o output -lm``; returns the library path."""
    if not gcc_available(cc):
        raise CodegenError(f"the C compiler {cc!r} is not on PATH; install it (apt-get install gcc)")
    cmd = [cc, "-shared", "-fPIC", *cflags, *[f"-I{d}" for d in include_dirs],
           *[os.fspath(s) for s in sources], "-o", os.fspath(output), "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise CodegenError(f"{cc} failed ({proc.returncode}):\n{' '.join(cmd)}\n{proc.stderr[-4000:]}")
    return os.fspath(output)


def load_library(path: str | os.PathLike[str]) -> ctypes.CDLL:
    try:
        return ctypes.CDLL(os.path.abspath(os.fspath(path)))
    except OSError as exc:
        raise CodegenError(f"cannot load the generated library {os.fspath(path)!r}: {exc}") from None


def as_double_ptr(a: np.ndarray) -> ctypes._Pointer:
    """A ctypes double* into a C-contiguous float64 array (the caller keeps the array alive)."""
    return a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))


def c_array(name: str, values: np.ndarray, ctype: str = "double", const: bool = True) -> str:
    """``static [const] double name[n] = {...};`` with round-trip precision."""
    flat = np.asarray(values).ravel()
    if ctype == "double":
        body = ", ".join(repr(float(v)) for v in flat)
    else:
        body = ", ".join(str(int(v)) for v in flat)
    body = body or "0"
    return f"static {'const ' if const else ''}{ctype} {name}[{max(len(flat), 1)}] = {{{body}}};\n"
