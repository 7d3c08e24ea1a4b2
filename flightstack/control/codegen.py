"""Build CasADi functions once into C shared libraries, cache them on disk, and call them with ctypes.

The control loop calls the NMPC's linearization function hundreds of times a second. CasADi's own Python call path
converts every argument to a ``DM`` and back (tens of microseconds per call); the generated C code called through
``ctypes`` on preallocated NumPy buffers costs a few microseconds. The shared library is cached under a key that
hashes everything the generated code depends on, so a second start (or another process of the same mission) loads
it instantly.

Cache folder: ``$FLIGHTSTACK_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/flightstack`` or ``~/.cache/flightstack``.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from flightstack.errors import FlightstackError

log = logging.getLogger(__name__)

Array = NDArray[np.float64]


class CodegenError(FlightstackError, RuntimeError):
    """Generating, compiling or loading a CasADi function failed."""


def cache_dir() -> Path:
    """Folder of the on-disk cache of compiled controller code."""
    env = os.environ.get("FLIGHTSTACK_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "flightstack"


def source_digest(paths: Sequence[Path]) -> str:
    """Hash of source files whose expressions end up in generated C code (part of a :func:`build_function` key),
    16 hex digits."""
    digest = hashlib.sha256()
    for path in paths:
        digest.update(Path(path).read_bytes())
    return digest.hexdigest()[:16]


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    return None


class CompiledFunction:
    """A dense-input, dense-output CasADi function called through ctypes.

    Parameters
    ----------
    lib_path : Path
        Shared library produced by :func:`build_function`.
    name : str
        Name of the function inside the library.
    in_shapes, out_shapes : list of tuple
        Shapes of the (dense) inputs and outputs, CasADi order (column-major).

    Notes
    -----
    Outputs are returned as views into buffers owned by this object: they are overwritten by the next call, so copy
    what must survive it.
    """

    def __init__(self, lib_path: Path, name: str, in_shapes: list[tuple[int, int]],
                 out_shapes: list[tuple[int, int]]) -> None:
        self._lib = ctypes.CDLL(str(lib_path))
        self._fn = getattr(self._lib, name)
        self._fn.restype = ctypes.c_int
        work = getattr(self._lib, name + "_work")
        sz = [ctypes.c_longlong() for _ in range(4)]
        work.argtypes = [ctypes.POINTER(ctypes.c_longlong)] * 4
        if work(*[ctypes.byref(s) for s in sz]) != 0:
            raise CodegenError(f"{name}_work failed")
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sz)
        self.in_shapes = in_shapes
        self.out_shapes = out_shapes
        self._in = [np.zeros(s, order="F") for s in in_shapes]
        self._in_flat = [buf.reshape(-1, order="F") for buf in self._in]  # views of the same memory
        self._out = [np.zeros(s, order="F") for s in out_shapes]
        self._iw = np.zeros(max(n_iw, 1), dtype=np.int64)
        self._w = np.zeros(max(n_w, 1))
        dp = ctypes.POINTER(ctypes.c_double)
        self._arg = (dp * max(n_arg, len(in_shapes)))(*[a.ctypes.data_as(dp) for a in self._in])
        self._res = (dp * max(n_res, len(out_shapes)))(*[r.ctypes.data_as(dp) for r in self._out])
        self._args = (self._arg, self._res, self._iw.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong)),
                      self._w.ctypes.data_as(dp), ctypes.c_int(0))

    def __call__(self, *inputs: Array | float) -> list[Array]:
        """Evaluate; each input is copied into its buffer (any array that reshapes to its shape, or a number for a
        1 x 1 input).

        The loops call these functions several times per tick with a handful of inputs each, so the copy avoids
        NumPy's shape helpers: an array's ``shape`` attribute is read once, and a number goes straight in.
        """
        if len(inputs) != len(self._in):
            raise CodegenError(f"{len(inputs)} inputs given, {len(self._in)} expected")
        for buf, flat, value in zip(self._in, self._in_flat, inputs, strict=False):  # counts checked above
            shape = getattr(value, "shape", None)
            if shape == buf.shape:
                buf[...] = value
            elif shape is not None and len(shape) == 1 and buf.shape[1] == 1:  # a vector into a column
                flat[...] = value
            elif not shape and flat.shape[0] == 1:  # a number (or a 0-d array) into a 1 x 1 input
                flat[0] = value
            else:
                buf[...] = np.reshape(value, buf.shape, order="F")
        if self._fn(*self._args) != 0:
            raise CodegenError("generated function reported an error")
        return self._out


def _casadi_fallback(fn, in_shapes: list[tuple[int, int]]) -> Callable[..., list[Array]]:
    def call(*inputs: Array) -> list[Array]:
        args = [np.reshape(v, s, order="F") for v, s in zip(inputs, in_shapes, strict=True)]
        return [np.asarray(r, dtype=float) for r in fn(*args)]

    return call


def build_function(make: Callable[[], object], key: str, name: str, in_shapes: list[tuple[int, int]],
                   out_shapes: list[tuple[int, int]], *, compile_code: bool = True,
                   opt_flags: str = "-O2") -> tuple[Callable[..., list[Array]], dict[str, float | str | bool]]:
    """Return a fast callable for the CasADi function ``make()``, compiled and cached under ``key``.

    Parameters
    ----------
    make : callable
        Builds the ``casadi.Function`` (only called when the cache misses or compilation is off).
    key : str
        Everything the generated code depends on, as text; hashed into the cache folder name.
    name : str
        Function name (a C identifier).
    in_shapes, out_shapes : list of tuple
        Dense shapes of the inputs and outputs.
    compile_code : bool
        ``False`` evaluates through CasADi's virtual machine (no compiler needed; slower).
    opt_flags : str
        Compiler optimization flags.

    Returns
    -------
    callable, dict
        The function (inputs -> list of output arrays) and build information (``build_s``, ``cached``, ``backend``,
        ``path``).

    Raises
    ------
    CodegenError
        If the compiler fails on the generated code.
    """
    start = time.perf_counter()
    # The shapes are part of the key: a library loaded with buffers of the wrong size would corrupt memory.
    digest = hashlib.sha256(repr((key, opt_flags, name, in_shapes, out_shapes)).encode()).hexdigest()[:20]
    folder = cache_dir() / f"{name}-{digest}"
    lib_path = folder / f"lib{name}.so"
    cc = _compiler() if compile_code else None
    if compile_code and cc is None:
        log.warning("no C compiler found: the NMPC runs in CasADi's virtual machine (several times slower)")
    if cc is None:
        fn = make()
        info = {"build_s": time.perf_counter() - start, "cached": False, "backend": "casadi-vm", "path": ""}
        return _casadi_fallback(fn, in_shapes), info
    cached = lib_path.exists()
    if not cached:
        fn = make()
        for i, shape in enumerate(out_shapes):
            sp = fn.sparsity_out(i)
            if not sp.is_dense() or (sp.size1(), sp.size2()) != tuple(shape):
                raise CodegenError(f"{name}: output {i} must be dense {shape}, is {sp.dim()} (use casadi.densify)")
        folder.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=folder.parent, prefix=f".{name}-") as tmp:
            tmp_path = Path(tmp)
            src = tmp_path / f"{name}.c"
            cwd = os.getcwd()
            try:
                os.chdir(tmp_path)
                fn.generate(f"{name}.c", {"with_header": False, "casadi_int": "long long int"})
            finally:
                os.chdir(cwd)
            out = tmp_path / f"lib{name}.so"
            cmd = [cc, *opt_flags.split(), "-fPIC", "-shared", "-fno-math-errno", str(src), "-o", str(out), "-lm"]
            log.info("compiling %s (%s)", name, " ".join(cmd[:3]))
            proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if proc.returncode != 0:
                raise CodegenError(f"compiling {name} failed: {proc.stderr[-2000:]}")
            folder.mkdir(parents=True, exist_ok=True)
            # Atomic publish so that concurrent processes building the same key never load a half-written file.
            os.replace(out, lib_path)
            (folder / "key.txt").write_text(key)
    compiled = CompiledFunction(lib_path, name, in_shapes, out_shapes)
    info = {"build_s": time.perf_counter() - start, "cached": cached, "backend": "c", "path": str(lib_path)}
    return compiled, info
