"""Element kernels compiled to C (casadi code generation + the system C compiler).

casadi evaluates an SX Function in its virtual machine at roughly 10 ns per instruction; the
3D element Lagrangian Hessian has ~5,700 instructions, so one call over 4,836 tets takes about
0.25 s, close to half of an IPOPT iteration of the stage-3 problem. The same kernels as C code
run 6-9x faster (measured on questionmark3d's kernels: element Hessian 0.128 -> 0.014 s, element
Lagrangian Hessian 0.249 -> 0.039 s per call over 4,836 elements; values agree to 1e-14
relative). The expressions, and so the derivatives, are unchanged: only where they are evaluated.

A compiled kernel has no derivatives of its own. The kernels that enter an expression casadi
differentiates (the element gradient: the NLP's equilibrium rows, which ``nlpsol``
differentiates once when it is created) get their Jacobian compiled into the same library
(``jac_<name>``, which ``casadi.external`` finds and differentiates through).

All kernels of one :class:`~characterdesign.fem.ElementKernels` set go into one C file, compiled
once per machine into a shared library kept in a cache folder and named by a hash of the C
source and the compiler command, then loaded with ``casadi.external``. A second run (or a second
FemModel with the same materials) loads the library without compiling.

Settings (environment):

``CHARACTERDESIGN_COMPILE``
    ``auto`` (default): compile the kernels of meshes with at least :data:`MIN_CELLS` elements;
    ``1``: always; ``0``: never (casadi's virtual machine everywhere).
``CHARACTERDESIGN_CACHE``
    Cache folder (default ``$XDG_CACHE_HOME/characterdesign`` or ``~/.cache/characterdesign``);
    the libraries live in its ``kernels/`` subfolder.
``CC``
    The C compiler (default ``cc``, else ``gcc``).

If no compiler is found, or compiling fails, a warning is logged once and the kernels run in
casadi's virtual machine: same results, slower.
"""

from __future__ import annotations

import hashlib
import logging
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

__all__ = ["MIN_CELLS", "compile_mode", "compiled_functions", "cache_dir", "wants_compiled"]

# From this many elements on, kernels are compiled (a set compiles in ~1-3 s once per machine;
# loading a cached one takes milliseconds). wormeye2d (840 triangles) ran 81 s compiled
# against 128 s uncompiled, the same design; the unit tests' small meshes stay uncompiled.
MIN_CELLS = 500
# -O2 without -ffast-math: IEEE semantics, the same operations as the virtual machine.
CFLAGS = ("-O2", "-fPIC", "-shared")

_lock = threading.Lock()
_loaded: dict[str, dict[str, ca.Function]] = {}
_warned: set[str] = set()


def compile_mode() -> str:
    """``"auto"``, ``"1"`` or ``"0"`` from ``CHARACTERDESIGN_COMPILE``."""
    mode = os.environ.get("CHARACTERDESIGN_COMPILE", "auto").strip().lower() or "auto"
    if mode in ("1", "yes", "true", "on"):
        return "1"
    if mode in ("0", "no", "false", "off"):
        return "0"
    if mode != "auto":
        raise ValueError(f"CHARACTERDESIGN_COMPILE must be auto, 1 or 0, got {mode!r}")
    return "auto"


def wants_compiled(n_cells: int, compiled: bool | None = None) -> bool:
    """Whether a FemModel of ``n_cells`` elements uses compiled kernels (``compiled``: the
    caller's explicit choice; None follows ``CHARACTERDESIGN_COMPILE``)."""
    if compiled is not None:
        return bool(compiled)
    mode = compile_mode()
    return mode == "1" or (mode == "auto" and n_cells >= MIN_CELLS)


def cache_dir() -> Path:
    """Folder of the compiled kernel libraries."""
    root = os.environ.get("CHARACTERDESIGN_CACHE")
    if root:
        base = Path(root)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        base = (Path(xdg) if xdg else Path.home() / ".cache") / "characterdesign"
    return base / "kernels"


def _compiler() -> list[str] | None:
    """The compiler command (``$CC`` may hold arguments, e.g. ``ccache gcc``), or None."""
    cc = os.environ.get("CC")
    if cc:
        parts = shlex.split(cc)
        exe = shutil.which(parts[0]) if parts else None
        return [exe, *parts[1:]] if exe else None
    exe = shutil.which("cc") or shutil.which("gcc")
    return [exe] if exe else None


def _warn_once(key: str, msg: str) -> None:
    if key not in _warned:
        _warned.add(key)
        log.warning(msg)


def compiled_functions(functions: dict[str, ca.Function], with_jacobian=()
                       ) -> dict[str, ca.Function] | None:
    """The given SX Functions compiled into one shared library and loaded, by key; None if
    that is not possible (the reason is logged once as a warning). The functions named in
    ``with_jacobian`` get their Jacobian compiled too, so the loaded function has a first
    derivative (an expression built from it can be differentiated once)."""
    cc = _compiler()
    if cc is None:
        _warn_once("cc", "no C compiler found (set CC): element kernels run in casadi's "
                         "virtual machine (same results, slower)")
        return None
    gen = ca.CodeGenerator("characterdesign_kernels", {"with_header": False})
    for name, f in functions.items():
        gen.add(f)
        if name in with_jacobian:
            # casadi's external() finds "jac_<name>" in the library and differentiates
            # the loaded function through it.
            gen.add(f.jacobian())
    src = gen.dump()
    key = hashlib.blake2b("\0".join([src, *cc, *CFLAGS, ca.__version__, sys.platform,
                                      platform.machine()]).encode(),
                          digest_size=12).hexdigest()
    with _lock:
        if key in _loaded:
            return _loaded[key]
        folder = cache_dir()
        lib = folder / f"kernels_{key}.so"
        if not lib.exists():
            try:
                _build(cc, src, lib)
            except (OSError, subprocess.SubprocessError) as exc:
                _warn_once(f"build:{exc}", f"compiling the element kernels failed ({exc}): "
                                           "they run in casadi's virtual machine")
                return None
        try:
            out = {name: ca.external(f.name(), str(lib)) for name, f in functions.items()}
        except RuntimeError as exc:
            _warn_once(f"load:{lib}", f"loading {lib} failed ({exc}): the element kernels run "
                                      "in casadi's virtual machine")
            return None
        _loaded[key] = out
        return out


def _build(cc: list[str], src: str, lib: Path) -> None:
    """Compile ``src`` into ``lib`` (atomically: a temporary name in the same folder, renamed
    when complete, so concurrent runs and interrupted compiles never leave a broken library)."""
    lib.parent.mkdir(parents=True, exist_ok=True)
    log.info("compiling element kernels into %s", lib)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        c_file = Path(tmp) / "kernels.c"
        c_file.write_text(src)
        tmp_lib = Path(tmp) / lib.name
        proc = subprocess.run([*cc, *CFLAGS, str(c_file), "-o", str(tmp_lib), "-lm"],
                              capture_output=True, text=True, timeout=600)
        if proc.returncode != 0:
            raise subprocess.SubprocessError(
                f"{Path(cc[0]).name} exited with {proc.returncode}: {proc.stderr.strip()[:500]}")
        os.replace(tmp_lib, lib)
