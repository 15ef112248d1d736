"""Checks of a loaded scan that catch wrong results before they happen.

A file can load cleanly and still be wrong for a build: landmarks of the wrong count
or far off the surface, faces wound clockwise (normals inwards), or units other than
millimetres. :func:`check_scan` finds these, fixes what can be fixed without guessing
(winding, a declared unit) and refuses the rest with an :class:`~mmbuild.errors.InputError`
naming the file and the fault.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mmbuild.errors import InputError
from mmbuild.landmarks import canonical_68
from mmbuild.mesh import TexturedMesh

__all__ = ["ScanReport", "check_landmarks", "check_scan", "landmark_scale", "orient_outwards",
           "signed_volume", "UNIT_GUESSES"]

log = logging.getLogger(__name__)

#: unit name -> millimetres per unit, the candidates a badly scaled scan is matched against
UNIT_GUESSES = {"metres": 1000.0, "centimetres": 10.0, "inches": 25.4, "micrometres": 1e-3}


@dataclass(frozen=True)
class ScanReport:
    """What :func:`check_scan` changed.

    Attributes
    ----------
    flipped : bool
        The faces were wound inwards and have been reversed.
    scale : float
        Factor applied to the vertices and landmarks (1.0: none).
    """

    flipped: bool = False
    scale: float = 1.0


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume swept by the faces seen from the area-weighted centroid.

    For a closed mesh with outward (counter-clockwise) faces this is its volume; for an
    open face scan it is positive when the normals point away from the centroid (which
    lies behind the face, inside the head).

    Parameters
    ----------
    vertices : (n, 3) float64
    faces : (m, 3) int64

    Returns
    -------
    float
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(n, axis=1)
    centre = (area[:, None] * (a + b + c) / 3.0).sum(0) / max(area.sum(), 1e-300)
    return float(np.einsum("ij,ij->", a - centre, n) / 6.0)


def orient_outwards(mesh: TexturedMesh) -> tuple[TexturedMesh, bool]:
    """Reverse the winding of a scan whose normals point inwards.

    Parameters
    ----------
    mesh : TexturedMesh

    Returns
    -------
    mesh : TexturedMesh
        A new mesh with ``faces`` (and ``faces_uv``) reversed, or ``mesh`` itself.
    flipped : bool
    """
    if signed_volume(mesh.vertices, mesh.faces) >= 0:
        return mesh, False
    fuv = None if mesh.faces_uv is None else np.ascontiguousarray(mesh.faces_uv[:, ::-1])
    return mesh.replace(faces=np.ascontiguousarray(mesh.faces[:, ::-1]), faces_uv=fuv), True


def landmark_scale(landmarks: np.ndarray) -> float:
    """Size of a 68-landmark configuration relative to the canonical adult face (mm).

    The RMS distance of the landmarks from their centroid over the canonical one's:
    about 1 for an adult face in millimetres (0.8-1.25 across people), 0.001 in metres.

    Parameters
    ----------
    landmarks : (68, 3) float64

    Returns
    -------
    float
    """
    def rms(x):
        return float(np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean()))
    return rms(np.asarray(landmarks, dtype=np.float64)) / rms(canonical_68())


def check_landmarks(mesh: TexturedMesh, *, expected: int | None = 68, max_offset: float = 0.1) -> None:
    """Refuse landmarks of the wrong count or far from the scan's surface.

    Parameters
    ----------
    mesh : TexturedMesh
    expected : int or None
        Required landmark count (None: any).
    max_offset : float
        Largest distance of a landmark from the nearest vertex, as a fraction of the
        scan's bounding-box diagonal.

    Raises
    ------
    InputError
    """
    lm = mesh.landmarks
    if lm is None:
        return
    if expected is not None and lm.shape[0] != expected:
        raise InputError(mesh.source, f"has {lm.shape[0]} landmarks; mmbuild needs the {expected} iBUG / "
                                      "Multi-PIE points in iBUG order (or no landmark file)")
    from scipy.spatial import cKDTree

    diag = float(np.linalg.norm(np.ptp(mesh.vertices, axis=0)))
    # a closed mouth legitimately puts inner-lip landmarks on one point; a collapsed set
    # (most landmarks on a few points) is a broken file or a failed landmark transfer
    tree = cKDTree(lm)
    groups = {min(g) for g in tree.query_ball_point(lm, 1e-6 * max(diag, 1e-300))}
    if len(groups) < max(3, lm.shape[0] // 2):
        raise InputError(mesh.source, f"its {lm.shape[0]} landmarks fall on only {len(groups)} distinct "
                                      "point(s): a collapsed landmark set")
    d, _ = cKDTree(mesh.vertices).query(lm)
    far = np.flatnonzero(d > max_offset * diag)
    if far.size:
        i = int(far[np.argmax(d[far])])
        raise InputError(mesh.source, f"landmark {i} lies {d[i]:.4g} units from the surface (the scan is "
                                      f"{diag:.4g} across); {far.size} landmark(s) are off the scan")


def check_scan(mesh: TexturedMesh, *, n_landmarks: int | None = 68, units: str = "mm",
               tolerance: float = 3.0) -> tuple[TexturedMesh, ScanReport]:
    """Check (and where it is safe, fix) a loaded scan before it enters a build.

    Parameters
    ----------
    mesh : TexturedMesh
    n_landmarks : int or None
        Required landmark count when the scan has landmarks.
    units : {"mm", "auto"} or None
        ``None``: no unit check (a scan unwrapped on its own may be in any unit).
        ``"mm"``: a scan whose landmarks are more than ``tolerance`` times larger or
        smaller than an adult face in millimetres is refused ("looks like metres").
        ``"auto"``: it is rescaled to millimetres by the unit that fits (metres,
        centimetres, inches), with a warning.
    tolerance : float

    Returns
    -------
    mesh : TexturedMesh
        The checked mesh (winding and scale fixed as reported).
    report : ScanReport

    Raises
    ------
    InputError
        Wrong landmark count, landmarks off the surface, a scale that fits no unit.
    """
    if units not in ("mm", "auto", None):
        raise InputError("units", f"must be 'mm', 'auto' or None, got {units!r}")
    check_landmarks(mesh, expected=n_landmarks)
    mesh, flipped = orient_outwards(mesh)
    if flipped:
        log.warning("%s: faces are wound clockwise (normals inwards); reversed", mesh.source)
    scale = 1.0
    if units is not None and mesh.landmarks is not None and mesh.landmarks.shape[0] == 68:
        s = landmark_scale(mesh.landmarks)
        if not (1.0 / tolerance <= s <= tolerance):
            unit, mm = min(UNIT_GUESSES.items(), key=lambda kv: abs(np.log(s * kv[1])))
            fits = 1.0 / tolerance <= s * mm <= tolerance
            what = (f"its landmarks span {s:.3g}× an adult face in millimetres"
                    + (f"; looks like {unit}" if fits else "; it fits no unit (mm, cm, m, in)"))
            if units == "auto" and fits:
                scale = mm
                log.warning("%s: %s; rescaled ×%g to millimetres", mesh.source, what, mm)
            else:
                raise InputError(mesh.source, what + (" (units = \"auto\" rescales it, or give its units in "
                                                      "scans.csv)" if fits else ""))
    if scale != 1.0:
        mesh = mesh.replace(vertices=mesh.vertices * scale, landmarks=mesh.landmarks * scale)
    return mesh, ScanReport(flipped=flipped, scale=scale)
