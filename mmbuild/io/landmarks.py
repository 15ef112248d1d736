"""Landmark files: menpo LJSON, iBUG PTS, text/CSV tables, ``.npy``; the sidecar convention.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import numpy as np

from mmbuild.errors import InputError
from mmbuild.io.files import _atomic_write, _decode_text, _existing_file, _write_bytes_atomic

log = logging.getLogger(__name__)

LANDMARK_SIDECAR_SUFFIXES = (".ljson", ".pts", ".lm.txt", ".txt", ".csv", ".npy")
"""Sidecar suffixes :func:`find_landmarks` tries, in this order."""


def find_landmarks(mesh_path) -> Path | None:
    """Find the landmark sidecar of a mesh file.

    Convention: a file next to the mesh with the same stem and one of the
    suffixes ``.ljson``, ``.pts``, ``.lm.txt``, ``.txt``, ``.csv``, ``.npy``; the
    first that exists in that order wins. For ``scans/ann.obj`` these are
    ``scans/ann.ljson``, ``scans/ann.pts``, ``scans/ann.lm.txt``,
    ``scans/ann.txt``, ``scans/ann.csv``, ``scans/ann.npy``.

    Parameters
    ----------
    mesh_path : path-like

    Returns
    -------
    Path or None
    """
    p = Path(mesh_path)
    for suffix in LANDMARK_SIDECAR_SUFFIXES:
        cand = p.with_name(p.stem + suffix)
        if cand.is_file():
            return cand
    return None


# menpo's older 68-point face labelling, met in the wild (e.g. menpo3d's james.ljson):
# label groups in this order, with consecutive masks; and the permutation that puts its
# points in the standard iBUG / Multi-PIE 68 order (jaw, brows, nose, eyes, mouth).
_MENPO_FACE_LABELS = (("chin", 17), ("leye", 6), ("reye", 6), ("leyebrow", 5), ("nose", 9),
                      ("reyebrow", 5), ("mouth", 20))
_IBUG_FROM_MENPO_FACE = np.r_[0:17, 29:34, 43:48, 34:43, 17:29, 48:68]


def _is_menpo_face_labelling(labels) -> bool:
    try:
        got = [(lab["label"], list(lab["mask"])) for lab in labels]
    except (KeyError, TypeError):
        return False
    want, start = [], 0
    for name, n in _MENPO_FACE_LABELS:
        want.append((name, list(range(start, start + n))))
        start += n
    return got == want


def _ljson_points(doc, path, expected):
    """Points (L, D) and labels from a menpo LJSON document (versions 1, 2 and 3)."""
    def points_of(lms):
        return [[np.nan if x is None else x for x in p] for p in lms["points"]]
    version = doc.get("version")
    try:
        groups = doc.get("groups")
        if isinstance(groups, dict):  # version 3: {"groups": {name: {"landmarks": {...}}}}
            named = {k: (points_of(g["landmarks"]), g.get("labels")) for k, g in groups.items()}
            if not named:
                raise InputError(path, "LJSON file has no landmark groups")
            pick = next(iter(named))
            if len(named) > 1:
                pick = next((k for k, (p, _) in named.items() if len(p) == expected), pick)
                log.warning("%s: %d landmark groups (%s); using '%s'", path, len(named),
                            ", ".join(f"{k}: {len(p)}" for k, (p, _) in named.items()), pick)
            return named[pick]
        if isinstance(groups, list):  # version 1: [{"label", "landmarks": [{"point": [...]}]}]
            return [[np.nan if x is None else x for x in lm["point"]]
                    for g in groups for lm in g["landmarks"]], None
        if "landmarks" in doc:  # version 2: {"landmarks": {"points": [...]}, "labels": [...]}
            return points_of(doc["landmarks"]), doc.get("labels")
    except (KeyError, TypeError, AttributeError):
        pass
    raise InputError(path, f"is not a menpo LJSON landmark file (version {version!r}; expected "
                           "'landmarks.points' or 'groups')")


def _read_pts(path, text):
    lines = [s.strip() for s in text.splitlines()]
    try:
        start = lines.index("{")
        end = lines.index("}", start)
    except ValueError:
        raise InputError(path, "is not an iBUG .pts file (no '{' ... '}' block)") from None
    n_declared = None
    for s in lines[:start]:
        m = re.match(r"n_points\s*:\s*(\d+)", s)
        if m:
            n_declared = int(m.group(1))
    rows = []
    for i, s in enumerate(lines[start + 1: end], start=start + 2):
        if not s:
            continue
        try:
            rows.append([float(x) for x in s.split()])
        except ValueError:
            raise InputError(path, f"line {i}: cannot parse '{s}' as numbers") from None
    if n_declared is not None and n_declared != len(rows):
        raise InputError(path, f"declares n_points: {n_declared} but holds {len(rows)} points")
    return rows


def _read_table(path, text):
    """Rows of numbers from a .txt/.csv file; the first line may be a header.

    Returns rows and whether every value is written as an integer.
    """
    rows, integral = [], True
    seen_data = False
    for i, line in enumerate(text.splitlines(), start=1):
        s = line.split("#", 1)[0].strip()
        if not s:
            continue
        toks = [t for t in re.split(r"[,;\s]+", s) if t]
        try:
            vals = [float(t) for t in toks]
        except ValueError:
            if not seen_data and not rows:
                seen_data = True  # a header line
                continue
            raise InputError(path, f"line {i}: cannot parse '{s}' as numbers") from None
        seen_data = True
        if rows and len(vals) != len(rows[0]):
            raise InputError(path, f"line {i} has {len(vals)} values, the lines before have "
                                   f"{len(rows[0])}")
        integral = integral and all(re.fullmatch(r"[+-]?\d+", t) for t in toks)
        rows.append(vals)
    return rows, integral


def _read_landmark_file(path, expected):
    """('points', (L, D) float64) or ('indices', (L,) int64) from any landmark file."""
    path = _existing_file(path)
    name = path.name.lower()
    if name.endswith(".npy"):
        try:
            a = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            raise InputError(path, f"cannot be read as a .npy array ({exc})") from None
        column = a.ndim == 1 or (a.ndim == 2 and a.shape[1] == 1)
        if np.issubdtype(a.dtype, np.integer) and column:
            return "indices", a.reshape(-1).astype(np.int64)
        if not np.issubdtype(a.dtype, np.number) or a.ndim != 2:
            raise InputError(path, f"holds a {a.dtype} array of shape {a.shape}; expected (L, 3) "
                                   "float positions or (L,) integer vertex indices")
        return "points", a.astype(np.float64)
    if not name.endswith((".ljson", ".json", ".pts", ".txt", ".csv")):
        raise InputError(path, f"unknown landmark format '{path.suffix}' (supported: .ljson, "
                               ".pts, .txt, .csv, .npy)")
    text = _decode_text(path.read_bytes(), path, "landmark")
    if name.endswith((".ljson", ".json")):
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(path, f"is not valid JSON ({exc})") from None
        except RecursionError:
            raise InputError(path, "is JSON nested too deeply to be a landmark file") from None
        if not isinstance(doc, dict):
            raise InputError(path, "is not a menpo LJSON landmark file (not a JSON object)")
        rows, labels = _ljson_points(doc, path, expected)
        if len(rows) == 68 and _is_menpo_face_labelling(labels):
            log.info("%s: menpo chin/leye/reye/leyebrow/nose/reyebrow/mouth labelling; points "
                     "reordered to the iBUG 68 order", path)
            rows = [rows[i] for i in _IBUG_FROM_MENPO_FACE]
    elif name.endswith(".pts"):
        rows = _read_pts(path, text)
    else:
        rows, integral = _read_table(path, text)
        if rows and len(rows[0]) == 1:
            if not integral:
                raise InputError(path, "holds one column of non-integer numbers; a single column "
                                       "must be vertex indices (integers)")
            return "indices", np.array(rows, dtype=np.int64).reshape(-1)
    if not rows:
        raise InputError(path, "holds no landmarks")
    try:
        lengths = {len(r) for r in rows}
    except TypeError:
        raise InputError(path, "landmark points must be lists of coordinates") from None
    if len(lengths) != 1:
        raise InputError(path, f"landmarks have differing dimensions {sorted(lengths)}")
    try:
        return "points", np.array(rows, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        bad = next((i for i, r in enumerate(rows)
                    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in r)), 0)
        raise InputError(path, f"landmark {bad} has a coordinate that is not a number "
                               f"({rows[bad]!r:.60})") from None


def _check_count(path, n, expected):
    if expected is not None and n != expected:
        raise InputError(path, f"holds {n} landmarks, expected {expected}")


def load_landmarks(path, *, vertices=None, n_vertices=None, expected=None) -> np.ndarray:
    """Load 3D landmarks.

    Parameters
    ----------
    path : path-like
        ``.ljson`` (menpo, versions 1-3; ``null`` coordinates are an error; a
        68-point file labelled with menpo's older ``chin, leye, reye, leyebrow,
        nose, reyebrow, mouth`` groups -- as menpo3d's ``james.ljson`` -- is
        reordered to the standard iBUG 68 order: jaw 0-16, brows 17-26, nose
        27-35, eyes 36-47, mouth 48-67),
        ``.pts`` (iBUG ``version: 1`` / ``n_points: N`` / ``{ x y z ... }``),
        ``.txt`` / ``.csv`` (whitespace-, comma- or semicolon-separated ``x y z``
        rows, ``#`` comments, optional header line) or ``.npy`` (``(L, 3)``).
        A file holding one integer column (or an integer ``.npy`` of shape
        ``(L,)``) is a list of vertex indices (0-based).
    vertices : (n, 3) float64, optional
        Mesh vertices that vertex indices refer to; required for index files.
    n_vertices : int, optional
        Expected number of mesh vertices (checked against ``vertices`` if both
        are given).
    expected : int, optional
        Required number of landmarks (e.g. 68).

    Returns
    -------
    (L, 3) float64

    Raises
    ------
    InputError
        Missing/unparsable file, 2D landmarks, wrong count, vertex indices without
        ``vertices`` or out of range, NaN/null coordinates.
    """
    kind, a = _read_landmark_file(path, expected)
    if kind == "indices":
        if vertices is None:
            _check_indices(path, a, n_vertices)
            raise InputError(path, f"holds {a.size} vertex indices; pass vertices= to turn them "
                                   "into positions")
        v = np.asarray(vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"vertices must have shape (n, 3), got {v.shape}")
        if n_vertices is not None and n_vertices != v.shape[0]:
            raise ValueError(f"n_vertices={n_vertices} but vertices has {v.shape[0]} rows")
        _check_indices(path, a, v.shape[0])
        _check_count(path, a.size, expected)
        return v[a].copy()
    if a.ndim != 2 or a.shape[1] != 3:
        dim = a.shape[1] if a.ndim == 2 else a.ndim
        if dim == 2:
            raise InputError(path, f"holds 2D landmarks ({a.shape[0]} x 2); mmbuild needs 3D "
                                   "landmarks in the mesh frame (x y z per point) or vertex "
                                   "indices")
        raise InputError(path, f"landmarks must have 3 coordinates (x y z), got shape {a.shape}")
    _check_count(path, a.shape[0], expected)
    if not np.isfinite(a).all():
        bad = int(np.flatnonzero(~np.isfinite(a).all(axis=1))[0])
        raise InputError(path, f"landmark {bad} has missing (null) or NaN/inf coordinates")
    return a


def _check_indices(path, idx, n):
    if idx.size and idx.min() < 0:
        raise InputError(path, f"vertex index {int(idx.min())} is negative")
    if n is not None and idx.size and idx.max() >= n:
        raise InputError(path, f"vertex index {int(idx.max())} is out of range for a mesh with "
                               f"{n} vertices")


def load_landmark_indices(path, *, n_vertices=None, expected=None) -> np.ndarray:
    """Load landmarks stored as vertex indices (e.g. a template's 68 landmark vertices).

    Parameters
    ----------
    path : path-like
        ``.txt`` / ``.csv`` with one integer column, or an integer ``.npy`` of shape ``(L,)``.
    n_vertices : int, optional
        Size of the mesh the indices refer to (range check).
    expected : int, optional
        Required number of landmarks.

    Returns
    -------
    (L,) int64
        0-based vertex indices.
    """
    kind, a = _read_landmark_file(path, expected)
    if kind != "indices":
        raise InputError(path, "holds landmark positions, not vertex indices")
    _check_indices(path, a, n_vertices)
    _check_count(path, a.size, expected)
    return a


def save_landmarks(path, landmarks) -> Path:
    """Write landmarks, atomically, in the format the suffix names.

    Parameters
    ----------
    path : path-like
        ``.ljson`` (menpo version 2), ``.pts`` (iBUG layout, 3 columns),
        ``.txt`` / ``.lm.txt`` (``x y z`` rows), ``.csv`` (``x,y,z`` with header)
        or ``.npy``. Text formats use shortest round-trip precision.
    landmarks : (L, 3) float
        Positions, or ``(L,)`` int vertex indices (``.txt``/``.csv``/``.npy`` only).

    Returns
    -------
    Path
        ``path``.
    """
    path = Path(path)
    a = np.asarray(landmarks)
    name = path.name.lower()
    if a.ndim == 1 and np.issubdtype(a.dtype, np.integer):
        if name.endswith(".npy"):
            return _atomic_write(path, lambda tmp: np.save(tmp, a.astype(np.int64)))
        if name.endswith((".txt", ".csv")):
            return _write_bytes_atomic(path, "".join(f"{i}\n" for i in a.tolist()).encode())
        raise ValueError(f"vertex indices can be saved as .txt, .csv or .npy, not {path.name}")
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"landmarks must have shape (L, 3) or be (L,) integers, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError("landmarks contain NaN/inf")
    if name.endswith(".npy"):
        return _atomic_write(path, lambda tmp: np.save(tmp, a))
    if name.endswith(".ljson"):
        doc = {"version": 2, "labels": [], "landmarks": {"points": a.tolist(), "connectivity": []}}
        return _write_bytes_atomic(path, json.dumps(doc, indent=1).encode())
    rows = [" ".join(map(repr, r)) for r in a.tolist()]
    if name.endswith(".pts"):
        text = f"version: 1\nn_points: {a.shape[0]}\n{{\n" + "\n".join(rows) + "\n}\n"
    elif name.endswith(".csv"):
        text = "x,y,z\n" + "\n".join(",".join(map(repr, r)) for r in a.tolist()) + "\n"
    elif name.endswith(".txt"):
        text = "\n".join(rows) + "\n"
    else:
        raise ValueError(f"unknown landmark format for {path.name} (use .ljson, .pts, .txt, "
                         ".csv or .npy)")
    return _write_bytes_atomic(path, text.encode())
