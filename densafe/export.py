"""The synthesized controller outside Python: a C99 source pair and a JSON document.

``densafe export DIR`` (:func:`export_policy`) writes the policy table of a saved result
(``result.npz`` of ``densafe run`` or :meth:`densafe.SynthesisResult.save`) for a robot's
firmware, a C++ node or another language, with the same arithmetic as
:class:`densafe.GridPolicy`: multilinear interpolation, clamping to the box on bounded axes
(or NaN), the wrap on periodic axes, and no normal input for a non-finite state. The file
formats, the C function's contract and its return codes are in ``docs/export.md``.

- ``fmt="c"``: ``NAME.h`` (the declarations) and ``NAME.c`` (the grid, the table as
  ``static const double`` or ``float`` and ``int densafe_policy(const double x[n], double
  u[m])``), plain C99 with ``<math.h>`` only: no allocation, no global state.
- ``fmt="json"``: the grid, the axes, the table and the outside mode (:func:`read_policy_json`
  reads it back).

Every file is written atomically; the source is read without pickle.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from densafe._version import __version__
from densafe.errors import InvalidInput
from densafe.grid import WRAP_LIMIT, Grid
from densafe.io import MANIFEST, atomic_write_text, load_manifest, read_result_file, sha256_file
from densafe.policy import OUTSIDE_MODES, GridPolicy, read_runtime_policy

__all__ = ["FORMATS", "PRECISIONS", "JSON_FORMAT", "PolicySource", "read_policy_source",
           "Export", "export_policy", "output_paths", "c_source", "policy_json", "read_policy_json"]

#: The formats of :func:`export_policy`.
FORMATS = ("c", "json")
#: The C table's element type.
PRECISIONS = ("double", "float")
#: The ``format`` key of an exported JSON document.
JSON_FORMAT = "densafe.policy/1"
#: Default file names, beside the source ``result.npz``.
DEFAULT_NAMES = {"c": "policy.c", "json": "policy.json"}


@dataclass(frozen=True)
class PolicySource:
    """A saved policy and where it came from.

    Attributes
    ----------
    policy : GridPolicy
    path : Path
        The ``.npz`` read.
    sha256 : str
        Its sha256 (hex).
    run_id : str or None
        The run that wrote it, when its folder's ``run.json`` lists it with this sha256.
    """

    policy: GridPolicy
    path: Path
    sha256: str
    run_id: str | None


@dataclass(frozen=True)
class Export:
    """What :func:`export_policy` wrote.

    Attributes
    ----------
    files : tuple of Path
        C: the header, then the source; JSON: the document.
    source : PolicySource
        The policy exported and where it came from.
    fmt, precision, outside : str
        The options of the export.
    """

    files: tuple[Path, ...]
    source: PolicySource
    fmt: str
    precision: str
    outside: str

    def summary(self) -> str:
        """One line: the files, the grid, the options and the source."""
        pol, src = self.source.policy, self.source
        g = pol.grid
        table = f", {self.precision} table" if self.fmt == "c" else ""
        run = f"run {src.run_id}" if src.run_id else "no run id"
        return (f"wrote {', '.join(map(str, self.files))}: grid {'x'.join(map(str, g.shape))} "
                f"({g.size} nodes), {pol.n_inputs} input(s), outside={self.outside}{table}, "
                f"from {src.path} ({run})")


def read_policy_source(path: str | os.PathLike[str], *, outside: str = "clamp") -> PolicySource:
    """Read the policy saved at ``path`` (a run folder or a ``.npz``), without pickle.

    A ``run.json`` beside the file that lists it must list it with its present sha256 (the
    run id is then recorded in the export); a file changed since its run is refused.

    Raises
    ------
    FileNotFoundError
        Nothing saved at ``path``.
    ValueError
        A file that is not a densafe result, a policy table that is not finite, a result
        changed since the run that wrote it, or one whose ``result.json`` records a runtime
        policy mode other than ``"interp"`` (``[verify] policy_mode = "commit"``): the
        exports are multilinear, and writing them would ship another controller than the
        one verified.
    """
    p, _, grid, table = read_result_file(os.fspath(path))
    _refuse_other_modes(p)
    policy = GridPolicy(grid, table, outside)
    digest = sha256_file(p)
    run_id = None
    if (p.parent / MANIFEST).is_file():
        man = load_manifest(p.parent)
        listed = man["files"].get(p.name)
        if listed is not None:
            if listed != digest:
                raise InvalidInput(f"{p}: changed since run {man['run_id']} wrote it (its sha256 "
                                 f"is not the one in {p.parent / MANIFEST})")
            run_id = str(man["run_id"])
    return PolicySource(policy, p, digest, run_id)


def output_paths(out: str | os.PathLike[str], fmt: str) -> tuple[Path, ...]:
    """The files an export to ``out`` writes: ``(NAME.h, NAME.c)`` for C (``out`` ends in
    ``.c`` or ``.h``), ``(out,)`` for JSON."""
    _check_choice(fmt, FORMATS, "fmt")
    p = Path(out)
    if fmt == "json":
        return (p,)
    if p.suffix not in (".c", ".h") or not p.stem:
        raise InvalidInput(f"`out` must name the C file NAME.c (NAME.h is written beside it), "
                         f"got {os.fspath(out)!r}")
    if any(ch in p.name for ch in '"\\\n'):
        raise InvalidInput(f"`out`: {p.name!r} cannot be #included (a quote, backslash or newline)")
    return (p.with_suffix(".h"), p.with_suffix(".c"))


def _refuse_other_modes(p: Path) -> None:
    """Refuse a result whose verified runtime policy the exports cannot express."""
    side = p.with_suffix(".json")
    if not side.is_file():
        return
    try:
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InvalidInput(f"{side}: not a valid JSON sidecar ({err})") from err
    rec = read_runtime_policy(meta.get("runtime_policy") if isinstance(meta, dict) else None,
                              side)
    if rec["mode"] != "interp":
        raise InvalidInput(
            f"{p}: its runtime policy is mode {rec['mode']!r} ({side.name}'s "
            "`runtime_policy`, from [verify] policy_mode), which `densafe export` cannot "
            "express: the C and JSON exports interpolate the table multilinearly, another "
            "controller than the one verified. Use densafe.load_policy in Python, or run the "
            "scenario with `--set verify.policy_mode=\"interp\"` to verify and export the "
            "multilinear policy")


def export_policy(
    source: str | os.PathLike[str],
    out: str | os.PathLike[str] | None = None,
    *,
    fmt: str = "c",
    precision: str = "double",
    outside: str = "clamp",
) -> Export:
    """Write the policy saved at ``source`` as C99 source or JSON.

    Parameters
    ----------
    source : path
        A run folder of ``densafe run`` or a ``result.npz``.
    out : path, optional
        C: ``NAME.c``, with ``NAME.h`` written beside it (default ``policy.c`` beside the
        source); JSON: the file (default ``policy.json`` beside the source).
    fmt : {"c", "json"}
    precision : {"double", "float"}
        The element type of the C table (the arithmetic is double either way); JSON always
        holds the doubles.
    outside : {"clamp", "nan", "raise"}
        What a state outside the grid's box gets (:class:`densafe.GridPolicy`); in C,
        ``"raise"`` is ``"nan"`` plus the return code.

    Returns
    -------
    Export
        The files written (C: the header, then the source) and the policy's source.

    Raises
    ------
    ValueError
        A bad option, a source that is not a densafe result, or an ``out`` that cannot be
        written (checked before any file is read or written).
    """
    _check_choice(fmt, FORMATS, "fmt")
    _check_choice(precision, PRECISIONS, "precision")
    _check_choice(outside, OUTSIDE_MODES, "outside")
    if fmt == "json" and precision != "double":
        raise InvalidInput("`precision` applies to fmt='c' only (JSON holds the doubles)")
    src_path = Path(source)
    if out is None:
        base = src_path if src_path.is_dir() else src_path.parent
        out = base / DEFAULT_NAMES[fmt]
    targets = output_paths(out, fmt)
    for t in targets:
        _check_writable(t)
    src = read_policy_source(source, outside=outside)
    _check_not_the_run(targets, src.path)
    if fmt == "json":
        atomic_write_text(targets[0], _dump_json(policy_json(src)))
    else:
        header, body = c_source(src, precision=precision, header_name=targets[0].name)
        atomic_write_text(targets[0], header)
        atomic_write_text(targets[1], body)
    return Export(targets, src, fmt, precision, outside)


# ---------------------------------------------------------------------------- JSON
def policy_json(src: PolicySource) -> dict[str, Any]:
    """The JSON document of an export (keys in ``docs/export.md``)."""
    pol = src.policy
    g = pol.grid
    return {
        "format": JSON_FORMAT,
        "densafe_version": __version__,
        "source": {"file": os.fspath(src.path), "sha256": src.sha256, "run_id": src.run_id},
        "n_states": g.ndim,
        "n_inputs": pol.n_inputs,
        "outside": pol.outside,
        "grid": {"lo": g.lo.tolist(), "hi": g.hi.tolist(), "shape": list(g.shape),
                 "spacing": g.spacing.tolist(), "periodic": list(g.periodic)},
        "wrap_limit": WRAP_LIMIT,
        "u_min": pol.table.reshape(pol.n_inputs, -1).min(axis=1).tolist(),
        "u_max": pol.table.reshape(pol.n_inputs, -1).max(axis=1).tolist(),
        "axes": [a.tolist() for a in g.axes],
        "table": pol.table.tolist(),
    }


def _dump_json(doc: dict[str, Any]) -> str:
    # one key a line, each value compact: the metadata stays readable above the table
    items = [f"  {json.dumps(k)}: {json.dumps(v, separators=(',', ':'), allow_nan=False)}"
             for k, v in doc.items()]
    return "{\n" + ",\n".join(items) + "\n}\n"


def read_policy_json(path: str | os.PathLike[str], *, outside: str | None = None) -> GridPolicy:
    """The :class:`densafe.GridPolicy` of a JSON export (its own outside mode by default).

    Raises
    ------
    ValueError
        Not a densafe policy document, or keys that do not fit together.
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise InvalidInput(f"{p}: not valid JSON ({err})") from err
    if not isinstance(doc, dict) or doc.get("format") != JSON_FORMAT:
        raise InvalidInput(f"{p}: not a densafe policy document ({JSON_FORMAT})")
    try:
        g = doc["grid"]
        grid = Grid(g["lo"], g["hi"], g["shape"], periodic=[bool(v) for v in g["periodic"]])
        table = np.asarray(doc["table"], dtype=float)
        mode = doc["outside"] if outside is None else outside
        return GridPolicy(grid, table.reshape((int(doc["n_inputs"]), *grid.shape)), mode)
    except (KeyError, TypeError, ValueError) as err:
        raise InvalidInput(f"{p}: {err}") from err


# ------------------------------------------------------------------------------- C
def c_source(src: PolicySource, *, precision: str = "double",
             header_name: str = "policy.h") -> tuple[str, str]:
    """The C99 header and source of an export (the contract is in ``docs/export.md``)."""
    _check_choice(precision, PRECISIONS, "precision")
    pol = src.policy
    g = pol.grid
    m = pol.n_inputs
    flat = pol.table.reshape(m, -1)
    stored = flat.astype(np.float32) if precision == "float" else flat
    export_id = _export_id(pol, precision)
    guard = "DENSAFE_" + "".join(ch if ch.isalnum() else "_" for ch in header_name.upper())
    origin = (f"run {src.run_id}" if src.run_id else "no run id") + f", {src.path.name}"
    first = (f"/* Generated by densafe {__version__} (`densafe export`) from {_c_comment(src.path)}"
             f"\n * ({origin}, sha256 {src.sha256}).\n * Do not edit: export again. "
             "Contract: docs/export.md of densafe. */\n")
    header = _c_header(first, guard, pol, header_name, export_id)
    ctype = "float" if precision == "float" else "double"
    mode = OUTSIDE_MODES.index(pol.outside)
    strides = ", ".join(f"{s}L" for s in g.strides)
    body = first + f"""#include <math.h>

#include "{header_name}"

#if DENSAFE_EXPORT_ID != {export_id}UL
#error "{header_name} is not the header written with this file by densafe export"
#endif

#define WRAP_LIMIT_ 4503599627370496.0  /* 2^52 cells */
#define OUTSIDE_MODE_ {mode}  /* 0 clamp, 1 nan, 2 raise */

const double densafe_lo[DENSAFE_N] = {{{_c_list(g.lo)}}};
const double densafe_hi[DENSAFE_N] = {{{_c_list(g.hi)}}};
const double densafe_spacing[DENSAFE_N] = {{{_c_list(g.spacing)}}};
const long densafe_shape[DENSAFE_N] = {{{", ".join(f"{s}L" for s in g.shape)}}};
const int densafe_periodic[DENSAFE_N] = {{{", ".join(str(int(p)) for p in g.periodic)}}};
const double densafe_u_min[DENSAFE_M] = {{{_c_list(flat.min(axis=1))}}};
const double densafe_u_max[DENSAFE_M] = {{{_c_list(flat.max(axis=1))}}};
const char densafe_outside[] = "{pol.outside}";
const char densafe_precision[] = "{precision}";
const char densafe_run_id[] = "{_c_string(src.run_id or "")}";

static const long strides_[DENSAFE_N] = {{{strides}}};

/* the input at every node: table_[c * DENSAFE_NODES + sum_k i_k * strides_[k]], C order
   (the last axis fastest) */
static const {ctype} table_[DENSAFE_M * DENSAFE_NODES] = {{
{_c_table(stored, precision)}
}};

""" + _c_policy_function(ctype)
    return header, body


def _c_header(first: str, guard: str, pol: GridPolicy, header_name: str,
              export_id: str) -> str:
    """The export's header ``NAME.h`` (:func:`c_source`)."""
    g = pol.grid
    n, m = g.ndim, pol.n_inputs
    shape_s = " x ".join(map(str, g.shape))
    per_s = ", ".join(str(k) for k in range(n) if g.periodic[k]) or "none"
    return first + f"""#ifndef {guard}
#define {guard}

#define DENSAFE_N {n}  /* states: x[0 .. {n - 1}] */
#define DENSAFE_M {m}  /* inputs: u[0 .. {m - 1}] */
#define DENSAFE_NODES {g.size}L  /* grid {shape_s}; periodic axes: {per_s} */
#define DENSAFE_EXPORT_ID {export_id}UL  /* ties {Path(header_name).stem}.c to this header */

/* return codes of densafe_policy */
#define DENSAFE_OK 0         /* x in the grid's box: u is the multilinear table value */
#define DENSAFE_OUTSIDE 1    /* x finite, outside the box on a bounded axis: u is the value at
                                the nearest point of the box (outside mode "clamp") or NaN
                                ("nan", "raise"); this export: "{pol.outside}" */
#define DENSAFE_NONFINITE 2  /* a coordinate NaN or +-inf, or a periodic one 2^52 cells or more
                                from lo (no place in the period): u is NaN */

#ifdef __cplusplus
extern "C" {{
#endif

/* The policy u(x): multilinear interpolation of the table, periodic axes wrapped, bounded
   axes clamped to the box (or NaN, by the outside mode). Writes u[0 .. DENSAFE_M - 1] on
   every call (NaN when the return code says so) and returns DENSAFE_OK, DENSAFE_OUTSIDE
   or DENSAFE_NONFINITE. Reentrant: no global state, no allocation, about 2^n * (m + 2)
   multiplications. The same arithmetic as densafe.GridPolicy. */
int densafe_policy(const double x[DENSAFE_N], double u[DENSAFE_M]);

extern const double densafe_lo[DENSAFE_N];       /* the box: lo */
extern const double densafe_hi[DENSAFE_N];       /* hi (not a node on a periodic axis) */
extern const double densafe_spacing[DENSAFE_N];  /* node spacing */
extern const long densafe_shape[DENSAFE_N];      /* nodes per axis */
extern const int densafe_periodic[DENSAFE_N];    /* 1: the axis wraps, period hi - lo */
extern const double densafe_u_min[DENSAFE_M];    /* every u returned lies in */
extern const double densafe_u_max[DENSAFE_M];    /*   [u_min, u_max] (the table's range) */
extern const char densafe_outside[];             /* "clamp", "nan" or "raise" */
extern const char densafe_precision[];           /* the table's type: "double" or "float" */
extern const char densafe_run_id[];              /* the run that wrote the result ("" if none) */

#ifdef __cplusplus
}}
#endif

#endif /* {guard} */
"""


def _c_policy_function(ctype: str) -> str:
    """``densafe_policy``, the C function of the export's source (:func:`c_source`); the
    table's type is ``ctype``."""
    return f"""int densafe_policy(const double x[DENSAFE_N], double u[DENSAFE_M])
{{
    double frac[DENSAFE_N], w[1 << DENSAFE_N];
    long step[DENSAFE_N], off[1 << DENSAFE_N];
    long base = 0;
    int k, j, c, cnt, outside = 0;

    for (k = 0; k < DENSAFE_N; ++k) {{
        const double v = x[k];
        if (!isfinite(v) || (densafe_periodic[k]
                             && !(fabs((v - densafe_lo[k]) / densafe_spacing[k]) < WRAP_LIMIT_))) {{
            for (c = 0; c < DENSAFE_M; ++c) u[c] = NAN;
            return DENSAFE_NONFINITE;
        }}
        if (!densafe_periodic[k] && (v < densafe_lo[k] || v > densafe_hi[k])) outside = 1;
    }}
#if OUTSIDE_MODE_ != 0
    if (outside) {{
        for (c = 0; c < DENSAFE_M; ++c) u[c] = NAN;
        return DENSAFE_OUTSIDE;
    }}
#endif
    for (k = 0; k < DENSAFE_N; ++k) {{
        const long nk = densafe_shape[k];
        double t = (x[k] - densafe_lo[k]) / densafe_spacing[k];
        long i;
        if (densafe_periodic[k]) {{
            t = t - (double)nk * floor(t / (double)nk);
            if (t >= (double)nk || t < 0.0) t = 0.0;  /* rounding up to nk */
            i = (long)t;
            if (i > nk - 1) i = nk - 1;
            frac[k] = t - (double)i;
            /* the neighbour above the last node is node 0, across the seam */
            step[k] = i < nk - 1 ? strides_[k] : -(nk - 1) * strides_[k];
        }} else {{
            if (t < 0.0) t = 0.0;
            if (t > (double)(nk - 1)) t = (double)(nk - 1);
            i = (long)t;
            if (i > nk - 2) i = nk - 2;
            frac[k] = t - (double)i;
            step[k] = strides_[k];
        }}
        base += i * strides_[k];
    }}
    /* corner weights and offsets by doubling */
    w[0] = 1.0;
    off[0] = base;
    cnt = 1;
    for (k = 0; k < DENSAFE_N; ++k) {{
        for (j = 0; j < cnt; ++j) {{
            w[j + cnt] = w[j] * frac[k];
            off[j + cnt] = off[j] + step[k];
            w[j] *= 1.0 - frac[k];
        }}
        cnt *= 2;
    }}
    for (c = 0; c < DENSAFE_M; ++c) {{
        const {ctype} *tc = table_ + (long)c * DENSAFE_NODES;
        double acc = 0.0;
        for (j = 0; j < (1 << DENSAFE_N); ++j) acc += w[j] * (double)tc[off[j]];
        u[c] = acc;
    }}
    return outside ? DENSAFE_OUTSIDE : DENSAFE_OK;
}}
"""


def _c_literals(values: NDArray[Any], suffix: str = "") -> list[str]:
    """Shortest round-trip decimal literals of finite values (with a ``.0`` where needed)."""
    tokens: list[str] = np.asarray(values).ravel().astype(str).tolist()
    return [(t if any(ch in t for ch in ".e") else t + ".0") + suffix for t in tokens]


def _c_list(values: NDArray[Any]) -> str:
    return ", ".join(_c_literals(np.asarray(values, dtype=float)))


def _c_table(stored: NDArray[Any], precision: str) -> str:
    lits = _c_literals(stored, "f" if precision == "float" else "")
    per_line = 6
    return ",\n".join("    " + ", ".join(lits[i:i + per_line])
                      for i in range(0, len(lits), per_line))


def _c_string(text: str) -> str:
    """``text`` safe inside a C string literal: printable ASCII, no quote, backslash or ``?``."""
    return "".join(ch if " " <= ch <= "~" and ch not in '"\\?' else "_" for ch in text)


def _c_comment(path: Path) -> str:
    return os.fspath(path).replace("*/", "* /")


def _export_id(pol: GridPolicy, precision: str) -> str:
    g = pol.grid
    h = hashlib.sha256()
    h.update(repr((g.lo.tolist(), g.hi.tolist(), g.shape, g.periodic, pol.outside,
                   precision)).encode())
    h.update(np.ascontiguousarray(pol.table).tobytes())
    return "0x" + h.hexdigest()[:8]


# ---------------------------------------------------------------------- the checks
def _check_choice(value: str, choices: Sequence[str], name: str) -> None:
    if value not in choices:
        raise InvalidInput(f"`{name}` must be one of {tuple(choices)}, got {value!r}")


def _check_writable(path: Path) -> None:
    """Refuse, before any work, a target that is a folder or lies in an unwritable one."""
    if path.is_dir():
        raise InvalidInput(f"`out`: {path} is a folder")
    parent = path.parent
    while not parent.exists():
        if parent == parent.parent:
            break
        parent = parent.parent
    if not parent.is_dir():
        raise InvalidInput(f"`out`: cannot write {path}: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InvalidInput(f"`out`: cannot write {path}: {parent} is not writable")


def _check_not_the_run(targets: Sequence[Path], source: Path) -> None:
    """Refuse to overwrite the source or a file of its run's set."""
    own = {source.resolve(), (source.parent / MANIFEST).resolve(),
           source.with_suffix(".json").resolve()}
    if (source.parent / MANIFEST).is_file():
        man = load_manifest(source.parent)
        own |= {(source.parent / f).resolve() for f in man["files"]}
    for t in targets:
        if t.resolve() in own:
            raise InvalidInput(f"`out`: {t} is a file of the result being exported")
