"""C code generation for the planners' CasADi functions, compiled once and cached on disk."""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca

log = logging.getLogger(__name__)

#: functions larger than this are not compiled: gcc -O1 took 16 s on OT-MPC's whole-horizon linearisation of 155k
#: instructions (the default configuration) and 4.3 min on its 843k (the SITL's measured sensor model, 10 RK4
#: substeps), 2026-12-21; its stage-mapped one compiles in 2 s and 37 s (2026-12-22)
MAX_INSTRUCTIONS = 400_000


def compile_cached(fn: ca.Function, instructions: int | None = None) -> tuple[ca.Function, bool, str]:
    """``fn`` compiled to C (-O1) once and cached on disk, keyed by a hash of the function.

    Falls back to ``fn`` itself (with the reason) when it is larger than :data:`MAX_INSTRUCTIONS` (its own
    count, or ``instructions`` for a function that calls others: an MX function counts its calls as one each),
    no compiler is present or compilation fails.
    Cache directory: ``$SLOT_COMPANION_CACHE`` or ``~/.cache/slot-companion``.
    """
    n = fn.n_instructions() if instructions is None else int(instructions)
    if n > MAX_INSTRUCTIONS:
        return fn, False, f"{fn.name()} has {n} instructions (> {MAX_INSTRUCTIONS}): too large to compile; uncompiled"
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
            with open(cache / f"{name}.lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)  # another builder (a test worker, a second companion) waits
                if not lib.exists():
                    log.info("compiling %s to C once (cached in %s); this takes a while", fn.name(), cache)
                    _build(fn, name, cc, lib)
        return ca.external(fn.name(), str(lib)), True, f"compiled {lib}"
    except (OSError, subprocess.SubprocessError, RuntimeError) as exc:
        return fn, False, f"code generation failed ({type(exc).__name__}: {exc}); using the uncompiled solver"


def _build(fn: ca.Function, name: str, cc: str, lib: Path) -> None:
    """Generate ``fn``'s C code, compile it with ``cc`` and move the library to ``lib`` atomically."""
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
        os.replace(staged, lib)  # atomic: a process that checks without the lock never loads a partial file
