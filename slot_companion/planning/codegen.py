"""C code generation for the planners' CasADi functions, compiled once and cached on disk."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca


def compile_cached(fn: ca.Function) -> tuple[ca.Function, bool, str]:
    """``fn`` compiled to C (-O1) once and cached on disk, keyed by a hash of the function.

    Falls back to ``fn`` itself (with the reason) when no compiler is present or compilation fails.
    Cache directory: ``$SLOT_COMPANION_CACHE`` or ``~/.cache/slot-companion``.
    """
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    if cc is None:
        return fn, False, "no C compiler found; using the uncompiled solver"
    key = hashlib.sha256(fn.serialize().encode()).hexdigest()[:16]
    name = f"{fn.name()}_{key}"
    cache = Path(os.environ.get("SLOT_COMPANION_CACHE", Path.home() / ".cache" / "slot-companion"))
    lib = cache / f"{name}.so"
    try:
        if not lib.exists():
            cache.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory() as tmp:
                gen = ca.CodeGenerator(f"{name}.c")
                gen.add(fn)
                gen.generate(tmp + os.sep)
                tmp_lib = Path(tmp) / lib.name
                subprocess.run(
                    [cc, "-O1", "-fPIC", "-shared", str(Path(tmp) / f"{name}.c"), "-o", str(tmp_lib), "-lm"],
                    check=True, capture_output=True, timeout=900,
                )
                staged = f"{lib}.{os.getpid()}.tmp"  # one name per builder process: no shared partial file
                shutil.copy(str(tmp_lib), staged)
                os.replace(staged, lib)  # atomic: concurrent builders never load a partial file
        return ca.external(fn.name(), str(lib)), True, f"compiled {lib}"
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        return fn, False, f"code generation failed ({type(exc).__name__}: {exc}); using the uncompiled solver"
