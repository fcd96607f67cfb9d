"""Load ``torch.save`` files without running code from them.

OpenScene's point clouds are pickled tuples of numpy arrays, its fused features pickled dicts of
tensors. Unpickling can execute arbitrary code, so these files are only ever read with
``torch.load(weights_only=True)``, whose restricted unpickler accepts tensors and plain Python
containers, plus an allow-list of exactly the numpy globals that rebuild arrays, dtypes and scalars.
A file that needs any other global is refused with an :class:`LSMError` naming it.
"""

from __future__ import annotations

import pickle
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import LSMError
from .safety import regular_file

__all__ = ["safe_torch_load", "allowed_globals"]

# Numeric, boolean and string dtype classes (numpy >= 1.25 has numpy.dtypes). Never ObjectDType:
# an object array's payload is itself a pickle of arbitrary objects.
_DTYPE_CLASSES = (
    "BoolDType", "Int8DType", "UInt8DType", "Int16DType", "UInt16DType", "Int32DType", "UInt32DType",
    "Int64DType", "UInt64DType", "LongLongDType", "ULongLongDType", "ByteDType", "UByteDType",
    "ShortDType", "UShortDType", "IntDType", "UIntDType", "LongDType", "ULongDType",
    "Float16DType", "Float32DType", "Float64DType", "LongDoubleDType",
    "Complex64DType", "Complex128DType", "CLongDoubleDType", "StrDType", "BytesDType",
)


def allowed_globals() -> list:
    """The allow-list handed to ``torch.serialization.safe_globals``.

    ``_reconstruct`` and ``scalar`` are listed under both module spellings, so files written with
    numpy 1.x (``numpy.core.multiarray``) and 2.x (``numpy._core.multiarray``) both load.
    """
    core = getattr(np, "_core", None) or np.core  # numpy 2.x / 1.x
    multiarray = core.multiarray
    out: list = [np.ndarray, np.dtype]
    for name in ("_reconstruct", "scalar"):
        fn = getattr(multiarray, name)
        out += [(fn, f"numpy.core.multiarray.{name}"), (fn, f"numpy._core.multiarray.{name}")]
    dtypes = getattr(np, "dtypes", None)
    if dtypes is not None:
        seen = set()
        for name in _DTYPE_CLASSES:
            cls = getattr(dtypes, name, None)
            if cls is not None and cls not in seen:
                seen.add(cls)
                out.append(cls)
    return out


_GLOBAL_RE = re.compile(r"GLOBAL\s+([\w.]+)")
_CLASS_RE = re.compile(r"(?:but got|function)\s+<?(?:class\s+)?'?([\w.<>]+)")


def _refused_global(message: str) -> str | None:
    """The global a weights-only unpickling error complains about, or None if it is not such an error."""
    m = _GLOBAL_RE.search(message)
    if m:
        return m.group(1)
    if "Can only build" in message or "Can only create new object" in message \
            or "reduce for unrecognized function" in message:
        m = _CLASS_RE.search(message)
        return m.group(1) if m else "an unknown class"
    return None


def _reason(e: BaseException) -> str:
    """A short cause: torch's own ``WeightsUnpickler error`` detail if present, else the first sentence."""
    text = str(e)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    lines = [ln.strip() for ln in text.strip().splitlines() if ln.strip()]
    first = lines[0].split(". ")[0].rstrip(".") if lines else ""
    return f"{e.__class__.__name__}: {first}" if first else e.__class__.__name__


def safe_torch_load(path: str | Path) -> Any:
    """``torch.load(path, weights_only=True, map_location="cpu")`` with the numpy allow-list.

    Returns whatever the file holds (tensors, numpy arrays, tuples, dicts, ...).

    Raises:
        LSMError: the file is missing or not a regular file, truncated or corrupt, or needs a pickle global that is not
            allow-listed (the message names the global).
    """
    path = regular_file(path)  # before opening: a FIFO would block
    try:
        with torch.serialization.safe_globals(allowed_globals()), warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # e.g. "Detected pickle protocol 4"
            return torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as e:
        g = _refused_global(str(e))
        if g is not None:
            raise LSMError(f"refused to load: the file needs the pickle global {g!r}, which is not allowed "
                           f"(only tensors, numpy arrays and plain containers are; loading other objects "
                           f"could run code from the file)", path=path, field="pickle") from None
        raise LSMError(f"not a readable torch file, truncated or corrupt ({_reason(e)}); "
                       f"expected a file written by torch.save", path=path) from None
    except Exception as e:  # torch raises RuntimeError, EOFError, ValueError, ... for damaged files
        raise LSMError(f"not a readable torch file, truncated or corrupt ({_reason(e)}); "
                       f"expected a file written by torch.save", path=path) from None
