"""Load untrusted pickles without running their code: the raw BridgeV2 `obs_dict.pkl` / `policy_out.pkl`
files and the messages of LeRobot's async inference protocol (`lerobot_emma.serve`).

A pickle can name any importable callable and have it called, so `pickle.load` on downloaded data or on
bytes from the network is arbitrary code execution. `SafeUnpickler` resolves globals from a table instead
of importing them: by default only what numpy arrays, dtypes and scalars need (under both the numpy 1.x
`numpy.core` and the numpy 2 `numpy._core` paths, for protocols 0-5) and builtin containers; `allowing`
adds plain data classes a caller expects (pickle rebuilds those with `__new__` and a `__dict__` update,
running none of their code). Anything else is refused before it runs.
"""

from __future__ import annotations

import collections
import io
import pickle
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global outside the allowlist; nothing it references was imported or called."""


def _latin1_encode(text: str, encoding: str) -> bytes:
    """Protocols 0-2 store `bytes` as `_codecs.encode(text, "latin1")`; admit that call and no other codec."""
    if not isinstance(text, str) or encoding != "latin1":
        raise ValueError(f"_codecs.encode({type(text).__name__}, {encoding!r}) is not a pickled bytes object")
    return text.encode("latin1")


def _numpy_globals() -> dict[tuple[str, str], Any]:
    """numpy 1.x pickles say `numpy.core.*`, numpy 2 says `numpy._core.*`; both map to the numpy 2 objects,
    so the deprecated `numpy.core` shim is never imported."""
    functions = {
        (
            "multiarray",
            "_reconstruct",
        ): np._core.multiarray._reconstruct,  # ndarray, protocols 0-4, object dtype
        ("multiarray", "scalar"): np._core.multiarray.scalar,  # numpy scalars (np.float64(...))
        ("numeric", "_frombuffer"): np._core.numeric._frombuffer,  # contiguous ndarray, protocol 5
    }
    table: dict[tuple[str, str], Any] = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): np.dtype}
    for (module, name), function in functions.items():
        for package in ("numpy.core", "numpy._core"):
            table[f"{package}.{module}", name] = function
    return table


def _builtin_globals() -> dict[tuple[str, str], Any]:
    """Containers and scalars that some protocols build by calling the type (`__builtin__`: protocols 0-2)."""
    types = (list, dict, tuple, set, frozenset, int, float, complex, bool, str, bytes, bytearray)
    table: dict[tuple[str, str], Any] = {
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("_codecs", "encode"): _latin1_encode,
    }
    for module in ("builtins", "__builtin__"):
        table.update({(module, cls.__name__): cls for cls in types})
    return table


ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {**_numpy_globals(), **_builtin_globals()}


def allowing(*classes: type) -> dict[tuple[str, str], Any]:
    """`ALLOWED_GLOBALS` plus `classes`, each under its module and qualified name.

    Only for plain data classes without `__reduce__` or `__setstate__` of their own: unpickling one then
    calls `cls.__new__` and updates its `__dict__`, so none of its code runs.
    """
    for cls in classes:
        if "__reduce__" in vars(cls) or "__reduce_ex__" in vars(cls) or "__setstate__" in vars(cls):
            raise TypeError(f"{cls.__qualname__} customises its unpickling; it cannot be allow-listed")
    return {**ALLOWED_GLOBALS, **{(cls.__module__, cls.__qualname__): cls for cls in classes}}


class SafeUnpickler(pickle.Unpickler):
    """An Unpickler whose globals come only from `allowed` (default `ALLOWED_GLOBALS`); `source` (a file
    path, a peer) is named in its errors."""

    def __init__(
        self,
        file: BinaryIO,
        source: str | Path,
        allowed: Mapping[tuple[str, str], Any] = ALLOWED_GLOBALS,
    ) -> None:
        super().__init__(file)
        self._source = source
        self._allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self._allowed[module, name]
        except KeyError:
            extra = sorted(f"{m}.{n}" for m, n in self._allowed.keys() - ALLOWED_GLOBALS.keys())
            raise UnsafePickleError(
                f"{self._source}: refused to load global {module}.{name} "
                "(only numpy arrays/dtypes/scalars and builtin containers are allowed"
                + (f", and {', '.join(extra)})" if extra else ")")
            ) from None


def safe_load(
    file: BinaryIO, source: str | Path, allowed: Mapping[tuple[str, str], Any] = ALLOWED_GLOBALS
) -> Any:
    """Unpickle `file` with `SafeUnpickler`.

    Raises `UnsafePickleError` for a disallowed global and `pickle.UnpicklingError` naming `source` for a
    truncated or corrupt pickle (whatever the parser tripped on).
    """
    try:
        return SafeUnpickler(file, source, allowed).load()
    except UnsafePickleError:
        raise
    except Exception as e:  # malformed input can fail in any part of the parser
        raise pickle.UnpicklingError(
            f"{source}: truncated or corrupt pickle ({type(e).__name__}: {e})"
        ) from e


def safe_loads(data: bytes, source: str, allowed: Mapping[tuple[str, str], Any] = ALLOWED_GLOBALS) -> Any:
    """`safe_load` on bytes (a network message)."""
    return safe_load(io.BytesIO(data), source, allowed)


def load_pickle(path: str | Path) -> Any:
    """`safe_load` on a file with the default table; OSError if the file cannot be opened."""
    with open(path, "rb") as file:
        return safe_load(file, path)
