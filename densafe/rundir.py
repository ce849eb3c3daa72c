"""The run folder: its lock, its manifest and the staged set of a run's files.

A run's folder holds one run's files, written together after the synthesis and the
verification (:data:`RUN_FILES` and the figures). ``run.json`` (:data:`densafe.io.MANIFEST`),
written last, holds the run id and the sha256 of every file of the set.
``.densafe.lock`` (:data:`LOCK_FILE`) is the folder's lock (:func:`folder_lock`): one
``densafe run`` or ``verify`` at a time.

The set is built whole in a staging folder inside the run's folder, ``.staging-RUNID``
(:data:`STAGING_PREFIX`), and moved into place only when complete (:func:`_commit`): the
files, then ``run.json`` last. Until then the earlier run's files are untouched. The files of
the earlier run that the new set does not write again are removed only when they are
densafe's own (:func:`is_run_file`) and unchanged since that run wrote them (their sha256).
A move caught midway is finished by :func:`recover_staging`.

This module is part of the application layer (:mod:`densafe.app` uses it); the library never
imports it.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import shutil
import stat
import tempfile
import time
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from densafe.errors import DensafeError, InvalidInput
from densafe.io import MANIFEST, MANIFEST_FORMAT, TMP_SUFFIX, atomic_write_json, sha256_file

__all__ = ["LOCK_FILE", "RUN_FILES", "STAGING_PREFIX", "FIGURE_SUFFIXES", "FolderBusyError",
           "folder_lock", "is_run_file", "recover_staging"]

LOCK_FILE = ".densafe.lock"  # flock'ed by the process that writes the folder
RUN_FILES = ("result.npz", "result.json", "scenario.json", "verify.json", "report.json",
             "report.md", "report.html")
STAGING_PREFIX = ".staging-"  # + run id: where a run's set is built before it is moved in
SWAP = "swap.json"  # in the staging folder: the earlier run's files the set replaces
FIGURE_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg")
_PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")


class FolderBusyError(DensafeError, RuntimeError):
    """Another ``densafe`` process holds the run folder's lock."""



def _check_out(out_dir: Path) -> None:
    """Refuse an output folder that cannot be one, before any work (``--out`` named)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise InvalidInput(f"`--out` {out_dir}: is a file, not a folder")
    anc = out_dir
    while not anc.exists():
        if anc.parent == anc:
            break
        anc = anc.parent
    if anc.exists() and not anc.is_dir():
        raise InvalidInput(f"`--out` {out_dir}: {anc} is a file, not a folder")
    # a probe, not os.access: root passes os.access on a read-only file system
    try:
        fd, probe = tempfile.mkstemp(prefix=".densafe-probe.", suffix=TMP_SUFFIX, dir=anc)
        os.close(fd)
        os.unlink(probe)
    except OSError as err:
        raise InvalidInput(f"`--out` {out_dir}: cannot write in {anc} "
                         f"({err.strerror or type(err).__name__})") from err


@contextmanager
def folder_lock(folder: str | Path) -> Iterator[Path]:
    """Hold the run folder's lock (``.densafe.lock``, an advisory ``flock``) while inside.

    The lock file records the holder's pid. The operating system drops the lock when the
    holder exits, however it exits (``kill -9`` included), so a stale lock never blocks.

    Raises
    ------
    FolderBusyError
        When another process holds it; the message names the lock file and the pid.
    """
    d = Path(folder)
    lock = d / LOCK_FILE
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        try:
            pid = os.pread(fd, 64, 0).decode("ascii", "replace").strip() or "unknown"
        finally:
            os.close(fd)
        raise FolderBusyError(
            f"{d} is in use by another densafe run (pid {pid}, lock {lock}): wait for it to "
            "finish or choose another --out") from None
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode("ascii"), 0)
        yield lock
    finally:
        try:
            os.ftruncate(fd, 0)
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)


def _new_run_id() -> str:
    return time.strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:8]


def _manifest_doc(run_id: str, system: str, digests: dict[str, str]) -> dict[str, Any]:
    return {"format": MANIFEST_FORMAT, "run_id": run_id, "system": system, "files": digests}


def _write_manifest(d: Path, run_id: str, system: str, files: Sequence[str]) -> None:
    """``run.json``, written last: the run id and the sha256 of every file of the set."""
    atomic_write_json(d / MANIFEST, _manifest_doc(run_id, system,
                                                  {f: sha256_file(d / f) for f in files}))


def is_run_file(name: Any) -> bool:
    """Whether ``name`` can be a file of a run's set: one of :data:`RUN_FILES` or a plain
    figure name (``slices.png``, ``fig4_paths.png``: no folder, no leading dot, a figure
    suffix). Nothing else is ever moved or removed by a run (``notes.txt``, ``..``,
    ``checkpoint.npz`` and ``run.json`` are not run files)."""
    if not isinstance(name, str):
        return False
    if name in RUN_FILES:
        return True
    return bool(_PLAIN_NAME.fullmatch(name)) and name.lower().endswith(FIGURE_SUFFIXES)


def _old_files(d: Path) -> dict[str, str]:
    """The run files the folder's previous run listed in its manifest, with their sha256
    there (empty if none; names that are not run files are left out)."""
    try:
        man = _read_json(d / MANIFEST)
    except (OSError, ValueError):
        return {}
    files = man.get("files") if isinstance(man, dict) else None
    if not isinstance(files, dict):
        return {}
    return {f: h for f, h in files.items() if is_run_file(f) and isinstance(h, str)}


def _unchanged(path: Path, digest: str) -> bool:
    """``path`` is a plain file (no link) whose sha256 is ``digest``."""
    try:
        if not stat.S_ISREG(os.lstat(path).st_mode):
            return False
        return sha256_file(path) == digest
    except OSError:
        return False


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _stage(d: Path, run_id: str, manifest: dict[str, Any], replaces: dict[str, str]) -> None:
    """Finish a staging folder: ``swap.json`` (the earlier run's files the set replaces, with
    their sha256) and then its manifest, which marks the staged set complete."""
    staging = d / f"{STAGING_PREFIX}{run_id}"
    atomic_write_json(staging / SWAP, {"run_id": run_id, "remove": replaces})
    atomic_write_json(staging / MANIFEST, manifest)
    _fsync_dir(staging)


def _commit(d: Path, staging: Path) -> None:
    """Move a complete staged set into the run folder ``d``, ``run.json`` last.

    The earlier manifest goes first, so that a folder caught midway has none (``densafe
    verify`` refuses it, and the next ``densafe run`` or ``verify`` finishes the move from
    the staging folder). Only run files (:func:`is_run_file`) are moved; of the earlier
    run's files that the set does not write again, only those unchanged since it wrote them
    are removed.
    """
    man = _read_json(staging / MANIFEST)
    plan = _read_json(staging / SWAP)
    files = man.get("files") if isinstance(man, dict) else None
    remove = plan.get("remove") if isinstance(plan, dict) else None
    if not isinstance(files, dict) or not isinstance(remove, dict) or not all(
            is_run_file(f) for f in files):
        raise InvalidInput(f"{staging}: not a densafe staging folder (its {MANIFEST} or {SWAP} "
                         "is not one densafe wrote); remove it")
    (d / MANIFEST).unlink(missing_ok=True)
    _fsync_dir(d)
    for f in files:
        src = staging / f
        if src.is_file() and not src.is_symlink():
            os.replace(src, d / f)
    for f, digest in remove.items():
        if is_run_file(f) and f not in files and isinstance(digest, str) and _unchanged(
                d / f, digest):
            (d / f).unlink(missing_ok=True)
    _fsync_dir(d)
    os.replace(staging / MANIFEST, d / MANIFEST)
    _fsync_dir(d)
    _drop_staging(staging)


def _drop_staging(staging: Path) -> None:
    try:
        if staging.is_dir() and not staging.is_symlink():
            shutil.rmtree(staging)
    except OSError:
        pass


def recover_staging(d: str | Path) -> list[Path]:
    """Finish what an interrupted run left in its folder (call it holding the lock).

    A staging folder whose set is complete (its ``run.json`` is there) was caught while it
    was being moved in: the move is finished. An incomplete one is removed (the earlier run
    was never touched). Returns the staging folders handled.
    """
    folder = Path(d)
    done = []
    for st in sorted(folder.glob(f"{STAGING_PREFIX}*")):
        if not st.is_dir() or st.is_symlink():
            continue
        if (st / MANIFEST).is_file() and (st / SWAP).is_file():
            try:
                _commit(folder, st)
            except ValueError:
                _drop_staging(st)
        else:
            _drop_staging(st)
        done.append(st)
    return done


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InvalidInput(f"{path}: not valid JSON ({err})") from err

