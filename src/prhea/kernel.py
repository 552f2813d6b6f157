"""prhea's native library (`prhea/_native*.so`): found, loaded with ctypes, and checked.

The library holds the batched rollouts (`_native.c`, bound in `prhea.sim.native`), the
learning step (`_learn.c`, bound in `prhea.learner`) and the thread pool both run on. It is
built at install as the extension module `prhea._native`, which Python can import but which
has no attributes: its functions are called through ctypes.

`load()` returns None where the library was not built, or where the environment variable
`PRHEA_NO_NATIVE` is set to anything but "" or "0" (prhea then runs on its fallbacks: Python
threads calling mj_step, and the JAX learner). A library whose interface differs from these
sources (an ABI version other than `ABI_VERSION`, or a struct of another size than its
ctypes mirror; typically a checkout whose C files changed after `pip install -e .`) is
refused with `StaleKernelError`, which names the command that rebuilds it.
"""

from __future__ import annotations

import ctypes
import importlib.util
import os
import sys
from functools import cache
from pathlib import Path

ABI_VERSION = 2  # PRHEA_ABI_VERSION in _native.h
DISABLE_VARIABLE = "PRHEA_NO_NATIVE"


class StaleKernelError(RuntimeError):
    """The built native library does not match prhea's sources; the message says how to
    rebuild it."""


def disabled() -> bool:
    """Whether `PRHEA_NO_NATIVE` asks prhea to run without its native library."""
    return os.environ.get(DISABLE_VARIABLE, "") not in ("", "0")


class Library:
    """The loaded library, with the thread pool's functions bound."""

    def __init__(self, cdll: ctypes.CDLL, path: str) -> None:
        self.cdll, self.path = cdll, path
        self.pool_create = self.function("prhea_pool_create", [ctypes.c_int32], ctypes.c_void_p)
        self.pool_destroy = self.function("prhea_pool_destroy", [ctypes.c_void_p], None)

    def function(self, name: str, argtypes: list, restype: object) -> ctypes._CFuncPtr:
        """The library's function `name`, typed; a library without it is stale."""
        try:
            function = getattr(self.cdll, name)
        except AttributeError:
            raise StaleKernelError(self._stale(f"it has no function {name}")) from None
        function.argtypes, function.restype = argtypes, restype
        return function

    def check_struct(self, size_function: str, mirror: type[ctypes.Structure]) -> None:
        """Refuse the library if its struct (sized by `size_function`) is not the size of
        its ctypes `mirror`."""
        size = self.function(size_function, [], ctypes.c_int64)()
        if size != ctypes.sizeof(mirror):
            raise StaleKernelError(
                self._stale(
                    f"its {size_function.removesuffix('_size')} has {size} bytes, "
                    f"{mirror.__name__} {ctypes.sizeof(mirror)}"
                )
            )

    def _stale(self, why: str) -> str:
        return stale_message(self.path, why)


def stale_message(path: str, why: str) -> str:
    return (
        f"prhea's native library {path} was built from other sources ({why}); "
        f"rebuild it with `{rebuild_command(path)}`, or set {DISABLE_VARIABLE}=1 to run "
        "without it"
    )


def rebuild_command(path: str) -> str:
    """The command that rebuilds the library at `path`: an editable install's, where it lies
    in a source checkout, else a reinstall."""
    root = Path(path).resolve().parents[2]  # <root>/src/prhea/_native*.so
    python = sys.executable or "python"
    if (root / "setup.py").is_file() and (root / "pyproject.toml").is_file():
        return f"{python} -m pip install --no-deps -e {root}"
    return f"{python} -m pip install --force-reinstall --no-deps prhea"


def load() -> Library | None:
    """The native library, or None if it was not built or `PRHEA_NO_NATIVE` is set.

    Raises `StaleKernelError` for a library of another ABI version."""
    return None if disabled() else _load()


@cache
def _load() -> Library | None:
    spec = importlib.util.find_spec("prhea._native")
    if spec is None or spec.origin is None:
        return None
    try:
        cdll = ctypes.CDLL(spec.origin)
    except OSError as exc:
        raise StaleKernelError(stale_message(spec.origin, f"it does not load: {exc}")) from None
    library = Library(cdll, spec.origin)
    version = library.function("prhea_abi_version", [], ctypes.c_int32)()
    if version != ABI_VERSION:
        raise StaleKernelError(
            library._stale(f"ABI version {version}, these sources {ABI_VERSION}")
        )
    return library
