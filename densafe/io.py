"""Atomic, pickle-free files: write to a temporary name in the same folder, then rename."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["atomic_savez", "atomic_write_text", "atomic_write_json", "load_npz"]


def _atomic(path: Path, write: Any, mode: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_savez(path: str | os.PathLike[str], **arrays: Any) -> Path:
    """``np.savez_compressed`` to ``path`` atomically; object arrays are refused."""
    p = Path(path)
    clean = {}
    for k, v in arrays.items():
        a = np.asarray(v)
        if a.dtype == object:
            raise ValueError(f"array {k!r} has dtype object; it would need pickle")
        clean[k] = a
    _atomic(p, lambda fh: np.savez_compressed(fh, **clean), "wb")  # type: ignore[arg-type]
    return p


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    p = Path(path)
    _atomic(p, lambda fh: fh.write(text), "w")
    return p


def atomic_write_json(path: str | os.PathLike[str], obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def load_npz(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """Load every array of an ``.npz`` file with ``allow_pickle=False``."""
    with np.load(Path(path), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
