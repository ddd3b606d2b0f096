"""Compiled CasADi functions: built by the system C compiler in a private scratch folder, kept in
a cache of shared libraries keyed by their source, and the one-line failure message.

A function's C source (CasADi's code generator) identifies it: the same source compiled with
the same flags and compiler is the same library, so :func:`compiled` compiles it once per
machine and every later process (a campaign's workers, the test suite's) loads the library
from the cache in milliseconds. The cache is ``$TERRAINFLIGHT_JIT_CACHE`` if set (empty: no
cache), else ``$XDG_CACHE_HOME/terrainflight/jit`` (default ``~/.cache/terrainflight/jit``);
deleting it only costs the next builds their compile time.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import platform
import re
import shutil
import subprocess
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import casadi as ca

JIT_PREFIX = "terrainflight-jit-"
"""Scratch folders are ``<tmp>/terrainflight-jit-<pid>-<random>``."""

CACHE_ENV = "TERRAINFLIGHT_JIT_CACHE"
"""Environment variable naming the cache folder of compiled functions (empty: no cache)."""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process: alive
        return True
    return True


def sweep_stale_jit_folders() -> list[Path]:
    """Remove the JIT scratch folders of processes that no longer run; returns the removed folders."""
    removed = []
    for folder in Path(tempfile.gettempdir()).glob(f"{JIT_PREFIX}*-*"):
        pid = folder.name[len(JIT_PREFIX) :].split("-", 1)[0]
        if folder.is_dir() and pid.isdigit() and not _alive(int(pid)):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


@contextlib.contextmanager
def scratch_folder() -> Iterator[Path]:
    """A private temporary folder for one build's scratch files (C source, objects), removed
    when the block ends -- the compiled library is loaded by then, so nothing is left behind,
    even by a process that is killed later. A process killed during the build cannot remove
    its folder; the folder's name carries the process id, and the next build in any process
    removes the folders of processes that no longer run (:func:`sweep_stale_jit_folders`).
    """
    sweep_stale_jit_folders()
    folder = tempfile.mkdtemp(prefix=f"{JIT_PREFIX}{os.getpid()}-")
    try:
        yield Path(folder)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def jit_failure_reason(exc: Exception) -> str:
    """One line saying why a build failed: the innermost line of the error (CasADi's trace or
    :func:`compiled`'s), without a source-location prefix (e.g. ``Compilation failed. Tried "gcc ..."``)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    return re.sub(r"^\S*\.(?:cpp|hpp|h):\d+:\s*", "", lines[-1])


def jit_cache_dir() -> Path | None:
    """The folder of cached compiled functions, None when ``$TERRAINFLIGHT_JIT_CACHE`` is empty."""
    env = os.environ.get(CACHE_ENV)
    if env is not None:
        return Path(env) if env else None
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "terrainflight" / "jit"


def _compiler() -> str:
    return os.environ.get("CC") or "gcc"


def compiled(f: ca.Function, flags: Sequence[str]) -> ca.Function:
    """``f`` compiled to C by the system compiler and loaded back (a CasADi external function).

    The generated source, the flags, the compiler and the machine make the cache key; a cached
    library is loaded without compiling. The scratch files (source, objects) go to a private
    temporary folder (:func:`scratch_folder`), removed before returning; a library is
    written into the cache atomically, so concurrent processes compiling the same function
    each leave a whole one.

    Raises
    ------
    RuntimeError
        The compiler is missing or fails ("Compilation failed. Tried ...", one line from
        :func:`jit_failure_reason`).
    """
    name = f.name()
    with scratch_folder() as folder:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        gen.add(f)
        source = Path(gen.generate(str(folder) + os.sep))
        cc = _compiler()
        key = hashlib.sha256(
            b"\0".join(
                [source.read_bytes(), " ".join(flags).encode(), cc.encode(), platform.machine().encode()]
            )
        ).hexdigest()[:24]
        cache = jit_cache_dir()
        cached = cache / f"{name}-{key}.so" if cache is not None else None
        lib = cached
        if cached is None or not cached.is_file():
            built = folder / f"{name}.so"
            cmd = [cc, "-shared", "-fPIC", *flags, str(source), "-o", str(built), "-lm"]
            try:
                subprocess.run(cmd, check=True, capture_output=True, cwd=folder)
            except FileNotFoundError:
                raise RuntimeError(f'Compilation failed. Tried "{" ".join(cmd)}": {cc} not found') from None
            except subprocess.CalledProcessError as exc:
                err = (exc.stderr or b"").decode(errors="replace").strip().splitlines()
                raise RuntimeError(
                    f'Compilation failed. Tried "{" ".join(cmd)}": {err[0] if err else exc.returncode}'
                ) from None
            lib = built  # loaded before the scratch folder goes
            if cached is not None:
                try:
                    cached.parent.mkdir(parents=True, exist_ok=True)
                    tmp = cached.parent / f".{built.name}.{os.getpid()}.tmp"
                    shutil.copyfile(built, tmp)
                    os.replace(tmp, cached)
                    lib = cached
                except OSError:
                    pass  # a read-only cache: this process's library only
        return ca.external(name, str(lib))
