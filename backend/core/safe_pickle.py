"""The one restricted unpickler: every pickle DexStudio reads (DAPG demo files, the released
mjrl policies) goes through `restricted_loads`, which resolves only the globals a caller
allows and refuses everything else before it can run.

`NUMPY_GLOBALS` admits numpy arrays, dtypes and scalars (numpy ≥ 2's `numpy._core` and the
`numpy.core` names older versions wrote) and `OrderedDict`: what a demo pickle needs. The mjrl
policy importer extends it with inert stand-ins of its classes (backend.learn.mjrl_import).
Persistent ids are refused too.
"""

from __future__ import annotations

import io
import pickle
from collections import OrderedDict
from typing import Any

import numpy as np

try:  # numpy ≥ 2 keeps the reconstructors in numpy._core; older versions in numpy.core
    from numpy._core.multiarray import _reconstruct as _np_reconstruct
    from numpy._core.multiarray import scalar as _np_scalar
except ImportError:  # pragma: no cover - numpy < 2
    from numpy.core.multiarray import _reconstruct as _np_reconstruct
    from numpy.core.multiarray import scalar as _np_scalar


class UnsafePickleError(pickle.UnpicklingError):
    """The pickle names a global outside the allow-list; nothing from it was run."""


#: (module, name) → the object a pickle may reference: numpy arrays and plain containers.
NUMPY_GLOBALS: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    ("numpy.core.multiarray", "_reconstruct"): _np_reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _np_reconstruct,
    ("numpy.core.multiarray", "scalar"): _np_scalar,
    ("numpy._core.multiarray", "scalar"): _np_scalar,
    ("collections", "OrderedDict"): OrderedDict,
}


class RestrictedUnpickler(pickle.Unpickler):
    """An Unpickler whose globals come only from `allowed` ((module, name) → object)."""

    def __init__(self, file: Any, allowed: dict[tuple[str, str], Any]) -> None:
        super().__init__(file)
        self.allowed = allowed

    def find_class(self, module: str, name: str) -> Any:
        try:
            return self.allowed[(module, name)]
        except KeyError:
            raise UnsafePickleError(
                f"refused to load pickle: it references {module}.{name}, which is not on the "
                "allow-list (nothing from the file was executed)") from None

    def persistent_load(self, pid: Any) -> Any:
        raise UnsafePickleError("refused to load pickle: persistent ids are not allowed")


def restricted_loads(data: bytes, allowed: dict[tuple[str, str], Any] = NUMPY_GLOBALS) -> Any:
    """Unpickle bytes with only the `allowed` globals available."""
    return RestrictedUnpickler(io.BytesIO(data), allowed).load()
