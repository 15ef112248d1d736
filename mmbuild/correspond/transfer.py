"""Landmarks for scans that have none, through functional maps ("Functional Faces").

Every scan gets a Laplace–Beltrami basis (cached on disk) and the face-specific
candidate functions of :func:`mmbuild.correspond.descriptors.candidate_functions` (curvature,
shape index, boundary distance, HKS, WKS, texture colour and ICA channels...). A
functional map from each scan to a landmarked reference — pairwise (equation 8
with the orientation-preserving term, so left and right are never swapped) or
groupwise over the whole collection (equations 2 and 5: every cycle is the
identity by construction), optionally orthonormal — is converted to a point map
by nearest neighbours in the spectral embedding and refined by ZoomOut. The
reference's landmarks are then carried to every scan; :mod:`mmbuild.build`
uses them exactly like hand-placed landmarks.

Directions follow :mod:`mmbuild.correspond.fmaps`: ``C_rs`` maps functions on scan ``s`` to
functions on the reference ``r``; ``p2p_rs[i]`` is the vertex of scan ``s``
matched to vertex ``i`` of the reference.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

from mmbuild.correspond.descriptors import candidate_functions
from mmbuild.correspond.fmaps.groupwise import groupwise_maps
from mmbuild.correspond.fmaps.pairwise import descriptor_coefficients, pairwise_map
from mmbuild.correspond.fmaps.pointmaps import p2p_from_fmap
from mmbuild.correspond.fmaps.refine import zoomout
from mmbuild.errors import SCAN_FAULTS, InputError
from mmbuild.geometry.laplacian import Eigenbasis, cached_eigenbasis
from mmbuild.memo import ContentCache, content_key
from mmbuild.mesh import TexturedMesh, closest_points

__all__ = ["Spectrum", "spectrum", "lifted_evecs", "LandmarkTransfer", "transfer_landmarks", "register_landmarks",
           "refine_transfer", "registration_departure", "RegistrationReference", "registration_reference",
           "registration_basis", "SteppingStone", "stepping_stone", "try_stepping_stone",
           "transfer_to_each", "shipped_reference", "SHIPPED_REFERENCE_NAME"]

log = logging.getLogger(__name__)

#: Bumped when the transferred landmarks change for the same inputs (build caches key on it).
CORRESPOND_VERSION = 6  # 4: references above 1.5 REGISTER_REFERENCE_VERTICES as a copy; 5: appearance refinement;
#                          6: the refinement in the functional-map modes too

#: Every n-th HKS time and WKS energy used by the maps (see ``transfer_landmarks``).
SPECTRAL_EVERY = (3, 10)

#: Pull of the groupwise maps towards the orientation-aware pairwise maps (see
#: :func:`mmbuild.correspond.fmaps.groupwise.groupwise_maps` ``maps_prior``).
GROUP_MAPS_WEIGHT = 0.01

#: Eigenfunctions of the reference's displacement in the stages of the extrinsic registration
#: (:func:`mmbuild.correspond.register.register_to_scan`). Measured on 5 hard ICT scans (landmark error
#: before the build): up to 32 / 60: 3.88 / 3.59 mm from true correspondences.
REGISTER_SCHEDULE = (3, 6, 10, 16, 24, 32, 45, 60)

#: Millimetres per standard deviation of appearance in the registration's closest points:
#: measured (5 hard ICT scans, from the maps) 1.5 / 3 / 6 mm: 4.99 / 3.88 / 3.22 mm landmark error.
COLOR_WEIGHT = 6.0

#: Millimetres per standard deviation of appearance in :func:`register_landmarks`: on 6 hard ICT
#: scans with per-person painted skin (one ICT reference), 0 / 3 / 6 mm gave 4.13 / 3.80 / 4.56 mm
#: landmark error (brows, lashes and lips still correspond between people, the skin does not).
REGISTER_COLOR_WEIGHT = 3.0

#: Millimetres per 1/50 mm^-1 of mean curvature smoothed at 4 mm as a closest-point feature of
#: :func:`register_landmarks` (``shape_weight`` of :func:`mmbuild.correspond.register.register_to_scan`)
#: when the reference is one of the scans: the eye corners, nose wings, lip lines and chin pull it
#: along the scan. Four samples of 11 hard ICT scans (seeds 12-15, scan 0 registered onto the other
#: ten): landmark error 4.02 / 3.44 / 3.58 / 4.46 -> 3.94 / 3.04 / 3.22 / 3.60 mm (mean 3.88 -> 3.45),
#: dense spread 3.33 -> 2.99 mm (mean); issue 12's benchmark, one landmarked: spread 3.23 -> 3.04 mm,
#: landmark error 3.86 -> 3.66 mm; synthetic, one landmarked: 0.877 -> 0.856 mm. Not from the shipped
#: face: curvature from one source does not match another's (from three ICT scans onto menpo3d's real
#: James scan 6.67 -> 10.71 mm, from the shipped face onto James 5.24 -> 7.4 mm, and the benchmark
#: with no landmarks 4.72 -> 5.87 mm when the shipped face used it too).
REGISTER_SHAPE_WEIGHT = 60.0

#: Eigenfunctions of the reference's displacement in :func:`register_landmarks`, coarse to fine
#: (the same 6 scans: up to 60 / 100: 3.80 / 3.66 mm).
REGISTER_ONLY_SCHEDULE = (3, 6, 10, 16, 24, 32, 45, 60, 80, 100)

#: Smoothing of the displacement in :func:`register_landmarks` (Tikhonov weight per eigenvalue
#: rank, :func:`mmbuild.correspond.register.register_to_scan` ``smooth``). Two samples of 11 hard ICT
#: scans each, one ICT reference: 1e-4 / 1e-3 / 5e-3 / 1e-2 / 3e-2 / 1e-1 gave 4.92 / 4.21 / 3.83 / 3.96 /
#: 4.51 / 5.36 mm landmark error (the second sample 1e-3 / 1e-2: 4.19 / 3.34 mm), and the dense
#: correspondence spread over the face 4.45 -> 3.37 mm (second sample 4.21 -> 3.07 mm) from 1e-3 to 1e-2:
#: a freer displacement lets the flat cheeks, jaw and sides slide along the scan.
REGISTER_SMOOTH = 1e-2

#: Whether :func:`register_landmarks` solves the registration's rotation and scale with its
#: displacement (``similarity`` of :func:`mmbuild.correspond.register.register_to_scan`). Not by
#: default: it helps where the rigid search placed the reference too small (ICT-FaceKit, one
#: reference placed at 0.82-0.86 of the landmarks' similarity scale, jaw 10-15 mm off) and
#: costs a little elsewhere. Landmark error of hard ICT registrations, scan 0 onto ten others, six
#: samples: 3.942 / 3.036 / 3.270 / 3.602 / 2.854 / 2.799 -> 4.101 / 2.886 / 3.034 / 2.932 / 2.914 /
#: 2.826 mm (mean 3.25 -> 3.12); issue 12's benchmark (20 people, the first sample's reference):
#: one landmarked 3.01 -> 3.13 mm spread, 3.65 -> 3.75 mm landmark error; none 3.03 -> 3.24 and
#: 4.62 -> 5.06 mm.
REGISTER_SIMILARITY = False

#: Whether :func:`register_landmarks` moves the registered landmarks to where the scan's
#: appearance matches the reference's (:func:`mmbuild.correspond.appearance.refine_landmarks`;
#: matched where the skin is patterned, the brows, eyes and lips, and their smoothed shifts carried to
#: the rest). Hard ICT-FaceKit samples (seeds 12-15, scan 0 onto six others): landmark error before
#: the build 3.52 -> 2.92 mm. Not from the shipped synthetic face, whose painted skin is not a real
#: face's (matched, unsmoothed: 5.36 -> 5.35 and 4.70 -> 4.79 mm, the nose moved the wrong way).
REFINE_APPEARANCE = True

#: With no landmarked scan, at least this many scans to land before the build tries a stepping
#: stone: the shipped face registered onto the first scan, then that scan, with those landmarks,
#: onto the others, where it is nearer them than the shipped face is (:func:`registration_departure`
#: onto the second scan). On issue 12's 20 ICT people with no landmarks (a real scan is nearer real
#: ones than the synthetic face): spread 4.08 -> 3.36 mm, landmark error 4.87 -> 4.72 mm; on the
#: synthetic scans, whose mean the shipped face is, always going through a scan was worse (0.830 ->
#: 0.909 mm), which the departure test avoids.
STEPPING_STONE_MIN = 3

#: Below this share of the reference within 3 mm of the scan after the rigid search,
#: :func:`register_landmarks` also starts from the landmarks the shipped face finds (6 hard ICT
#: scans of a second sample: one placement 42 mm off had 0.34, the good ones 0.47-0.74).
SUSPECT_OVERLAP = 0.4

#: Vertices of the shipped reference face (:func:`shipped_reference`).
SHIPPED_REFERENCE_VERTICES = 8000

#: Vertex count of the decimated copies the spectral work runs on (see ``spectrum``); ``None``
#: (default): the full scans. 8000 makes the spectral work ~8k-vertex whatever the scan
#: (1.1-2 s per scan) but raised the maps' landmark error on 6 hard ICT scans 5.16 -> 5.54 mm.
DECIMATE_TO = None


#: Name (and ``source``) of the landmarked reference face that comes with the package.
SHIPPED_REFERENCE_NAME = "mmbuild-mean-face"


@lru_cache(maxsize=1)
def _shipped_reference() -> TexturedMesh:
    from mmbuild.datasets.synth.faces import make_face

    face = make_face(n_vertices=SHIPPED_REFERENCE_VERTICES, seed=20261218, texture_size=512,
                     name=SHIPPED_REFERENCE_NAME)
    return face.mesh.replace(source=f"<{SHIPPED_REFERENCE_NAME}: synthetic mean face, mmbuild.datasets.synth>")


#: eigenfunctions of the reference that the registration's displacement is made of
REGISTRATION_BASIS = 100

#: A reference of more than 1.5 times this many vertices is registered as a vertex-clustered
#: copy of about this many (:func:`registration_reference`): the closest-point terms sample 3000
#: of its points and the displacement is smooth, while its eigenpairs and every iteration's
#: normals cost in proportion to its size. (A copy of more than two thirds of the vertices would
#: save little for its coarser triangles.) A 52k-vertex reference onto six 53k-58k-vertex scans
#: (two threads, loading included): 5.86 -> 3.36 s per scan. Landmark error of four samples of ten
#: hard ICT scans from references of 21k / 28k / 38k / 28k vertices, each copied to 20k:
#: 3.942 / 3.036 / 3.224 / 3.602 -> 3.960 / 2.991 / 3.270 / 3.676 mm; issue 12's benchmark (its
#: 21k-vertex reference copied) 3.65 -> 3.76 mm after the build, hence the 1.5.
REGISTER_REFERENCE_VERTICES = 20000


@dataclass(frozen=True, eq=False)
class RegistrationReference:
    """The mesh :func:`register_landmarks` deforms in place of a reference.

    Attributes
    ----------
    mesh : TexturedMesh
        The reference itself, or (above 1.5 ``REGISTER_REFERENCE_VERTICES``) its vertex-clustered
        copy (:func:`mmbuild.correspond.register.decimate`), with the reference's landmarks.
    colors : (n_w, 3) float64 or None
        Its vertex colours (sampled from the reference's texture once).
    labels : (n_r,) int64 or None
        The copy's vertex each reference vertex was merged into (the nearest one for a vertex of
        a dropped piece); ``None`` when ``mesh`` is the reference.
    """

    mesh: TexturedMesh
    colors: np.ndarray | None
    labels: np.ndarray | None


_WORK = ContentCache(4)


def registration_reference(reference: TexturedMesh, *,
                           copy_vertices: int = REGISTER_REFERENCE_VERTICES) -> RegistrationReference:
    """The mesh that stands for ``reference`` in :func:`register_landmarks` (the last few are
    kept: a build registers one reference onto every scan, from several threads).

    Parameters
    ----------
    reference : TexturedMesh
        With ``landmarks`` (L, 3).
    copy_vertices : int
        Above 1.5 times this many vertices, a vertex-clustered copy of about this many is used.

    Returns
    -------
    RegistrationReference
    """
    from mmbuild.correspond.register import decimate

    if reference.landmarks is None:
        raise InputError(reference.source, "the reference needs landmarks to transfer")
    v = np.ascontiguousarray(reference.vertices, dtype=np.float64)

    def compute():
        if reference.n_vertices <= 1.5 * copy_vertices:
            return RegistrationReference(mesh=reference, colors=_colors(reference), labels=None)
        dec = decimate(reference, copy_vertices)
        copy = dec.mesh.replace(landmarks=np.asarray(reference.landmarks, dtype=np.float64))
        labels = dec.labels.copy()
        lost = labels < 0
        if lost.any():
            labels[lost] = cKDTree(copy.vertices).query(v[lost])[1]
        log.debug("%s: registered as a %d-vertex copy of its %d vertices", reference.name, copy.n_vertices,
                  reference.n_vertices)
        return RegistrationReference(mesh=copy, colors=_colors(copy), labels=labels.astype(np.int64))

    key = (content_key(v, np.asarray(reference.faces, dtype=np.int64),
                       np.asarray(reference.landmarks, dtype=np.float64)), reference.name, int(copy_vertices))
    return _WORK.get(key, compute)


def registration_basis(reference: TexturedMesh, *, cache_dir=None,
                       copy_vertices: int = REGISTER_REFERENCE_VERTICES) -> Eigenbasis:
    """The eigenbasis :func:`register_landmarks` deforms ``reference`` in (that of
    :func:`registration_reference`'s mesh for ``copy_vertices``, ``REGISTRATION_BASIS`` pairs;
    cached on disk in ``cache_dir`` when given)."""
    w = registration_reference(reference, copy_vertices=copy_vertices).mesh
    return cached_eigenbasis(w.vertices, w.faces, k=REGISTRATION_BASIS, cache_dir=cache_dir)


@lru_cache(maxsize=1)
def _shipped_basis() -> Eigenbasis:
    from mmbuild.geometry.laplacian import eigenbasis

    ref = registration_reference(_shipped_reference()).mesh
    return eigenbasis(ref.vertices, ref.faces, k=REGISTRATION_BASIS)


def shipped_reference() -> TexturedMesh:
    """The landmarked reference face that comes with the package.

    The built-in synthetic mean face (:func:`mmbuild.datasets.synth.faces.make_face` with no identity or
    expression, unposed: y up, facing +z, millimetres), remeshed to about
    ``SHIPPED_REFERENCE_VERTICES`` vertices, textured, with its 68 iBUG landmarks; generated
    deterministically on first use (about a second) and kept for the process. Used by a
    build in which no scan has landmarks.

    Returns
    -------
    TexturedMesh
        ``name`` is :data:`SHIPPED_REFERENCE_NAME`; a fresh copy each call (arrays shared,
        never to be modified).
    """
    return _shipped_reference().replace()


@dataclass(frozen=True, eq=False)
class Spectrum:
    """A scan's spectral description.

    Attributes
    ----------
    basis : Eigenbasis
    F : (n, p) float64
        Candidate functions (columns normalised), landmark functions excluded.
    names : list of str
        Column names of ``F``.
    mesh : TexturedMesh or None
        The mesh the basis and functions live on: a decimated copy of the scan
        (:func:`mmbuild.correspond.register.decimate`), or ``None`` for the scan itself.
    labels : (n,) int64 or None
        With ``mesh``: the vertex of the copy each scan vertex was merged into (-1: none).
    """

    basis: Eigenbasis
    F: np.ndarray
    names: list
    mesh: TexturedMesh | None = None
    labels: np.ndarray | None = None


def spectrum(mesh: TexturedMesh, *, k: int = 60, cache_dir=None, use_texture: bool = True,
             decimate_to: int | None = DECIMATE_TO) -> Spectrum:
    """Basis and candidate functions of a scan (landmarks are not used, so a landmarked
    reference and unlandmarked scans get the same functions).

    Parameters
    ----------
    mesh : TexturedMesh
    k : int
        Eigenpairs (the maps use the first 30; ZoomOut grows towards ``k``).
    cache_dir : path-like, optional
        Eigenbasis cache (see :func:`mmbuild.geometry.laplacian.cached_eigenbasis`).
    use_texture : bool
    decimate_to : int or None
        Meshes with more than 1.25 times this many vertices are decimated to about this
        many first (:func:`mmbuild.correspond.register.decimate`); the spectral work then costs the
        same whatever the scan's density, and :func:`transfer_landmarks` refines the
        landmarks on the full scan. ``None``: never.

    Returns
    -------
    Spectrum
    """
    work = labels = None
    if decimate_to is not None and mesh.n_vertices > 1.25 * decimate_to:
        from mmbuild.correspond.register import decimate

        dec = decimate(mesh, decimate_to)
        work, labels = dec.mesh, dec.labels
    m = mesh if work is None else work
    basis = cached_eigenbasis(m.vertices, m.faces, k=k, cache_dir=cache_dir)
    names, F = candidate_functions(m.replace(landmarks=None), basis, use_texture=use_texture)
    return Spectrum(basis=basis, F=F, names=list(names), mesh=work, labels=labels)


def lifted_evecs(mesh: TexturedMesh, *, k: int = 60, cache_dir=None,
                 decimate_to: int | None = DECIMATE_TO) -> np.ndarray:
    """The Laplace–Beltrami eigenvectors that :func:`spectrum` uses for ``mesh``, one row per
    vertex of ``mesh`` itself: on a decimated copy, each vertex takes the row of the copy's
    vertex it was merged into. Functional maps from :func:`transfer_landmarks` (``C_rs``) act
    on these.

    Parameters
    ----------
    mesh : TexturedMesh
    k : int
    cache_dir : path-like, optional
    decimate_to : int or None
        As in :func:`spectrum`.

    Returns
    -------
    (n, k) float64
    """
    if decimate_to is None or mesh.n_vertices <= 1.25 * decimate_to:
        return cached_eigenbasis(mesh.vertices, mesh.faces, k=k, cache_dir=cache_dir).evecs
    from mmbuild.correspond.register import decimate

    dec = decimate(mesh, decimate_to)
    e = cached_eigenbasis(dec.mesh.vertices, dec.mesh.faces, k=k, cache_dir=cache_dir).evecs
    return e[np.where(dec.labels < 0, 0, dec.labels)]


def _colors(mesh: TexturedMesh):
    from mmbuild.correspond.descriptors import vertex_texture

    return vertex_texture(mesh) if (mesh.has_texture or mesh.vertex_colors is not None) else None


def _spectral_kept(name: str, every: tuple) -> bool:
    for prefix, step in zip(("hks_", "wks_"), every):
        if name.startswith(prefix) and name[len(prefix):].isdigit():
            return int(name[len(prefix):]) % max(int(step), 1) == 0
    return True


def _common(spectra, every=(1, 1)):
    names = [n for n in spectra[0].names if all(n in s.names for s in spectra[1:]) and _spectral_kept(n, every)]
    if not names:
        raise InputError("spectra", "the scans share no candidate function")
    return names, [s.F[:, [s.names.index(n) for n in names]] for s in spectra]


@dataclass(frozen=True, eq=False)
class LandmarkTransfer:
    """Landmarks carried from the reference to one scan.

    Attributes
    ----------
    landmarks : (L, 3) float64
        Positions on the scan's surface (scan frame): each reference landmark's
        barycentric coordinates applied to the matches of its triangle's corners.
    vertex_ids : (L,) int64
        The scan vertex nearest each transferred landmark.
    C_rs : (k, k) float64 or None
        Functional map: functions on the scan -> functions on the reference (in the bases
        of the meshes the spectral work ran on: ``Spectrum.mesh`` where decimated); ``None``
        from :func:`register_landmarks`, which makes no map.
    p2p_rs : (n_r,) int64
        ``p2p_rs[i]`` = scan vertex matched to reference vertex ``i``.
    """

    landmarks: np.ndarray
    vertex_ids: np.ndarray
    C_rs: np.ndarray
    p2p_rs: np.ndarray


def transfer_landmarks(reference: TexturedMesh, scans: list, *, k: int = 30, k_basis: int = 60,
                       mode: str = "pairwise", orthonormal: bool = False, refine: bool | None = None,
                       zoom_step: int = 5, zoom_samples: int | None = 10000, spectral_every=SPECTRAL_EVERY,
                       extrinsic: bool = False, cache_dir=None, spectra: list | None = None) -> list:
    """Carry the reference's landmarks to scans without landmarks.

    Parameters
    ----------
    reference : TexturedMesh
        With ``landmarks`` (L, 3).
    scans : list of TexturedMesh
    k : int
        Functional map size.
    k_basis : int
        Eigenpairs computed per scan (ZoomOut refines up to this size).
    mode : {"pairwise", "groupwise"}
        Each scan against the reference, or all scans together (cycle-consistent).
    orthonormal : bool
        Groupwise maps on the product of orthogonal groups (section 3.2).
    refine : bool, optional
        ZoomOut refinement of each map (default: on without ``extrinsic``, off with it: on
        6 hard ICT scans the registration from the raw maps gave 3.07 mm landmark error,
        from ZoomOut-refined maps 3.24 mm, at 1.3x the time). Measured on synthetic faces:
        pairwise landmark error 3.1 -> 2.6 mm at 3-5x the cost, groupwise 8.4 -> 3.1 mm
        (their raw maps are less accurate); in a build with one landmarked reference
        and 10 functional-map scans it lowers the model's error from 0.98 to 0.92 mm.
    zoom_step : int
        ZoomOut growth of ``k`` per iteration.
    zoom_samples : int or None
        ZoomOut iterates on this many random vertices of each larger mesh (the final
        point map is dense); ``None``: all vertices.
    spectral_every : (int, int)
        Use every n-th HKS time and WKS energy of the candidate functions. The 30 HKS and
        100 WKS columns, smooth in time / energy and nearly redundant, otherwise outnumber
        the face-specific functions 130 to 15: measured landmark error with all / every
        (3, 10): ICT-FaceKit 5.38 / 4.89 mm, synthetic faces 2.51 / 2.54 mm.
    extrinsic : bool
        Refine the landmarks by registering the reference onto each scan, started from the
        point map (:func:`mmbuild.correspond.register.register_to_scan`). Off by default: on 6 hard
        ICT scans it lowered the landmark error before alignment (5.5 -> 3.1-3.3 mm), but in
        the 20-scan benchmark build (examples/bench_no_landmarks.py) some registrations
        failed and the model's spread grew to 5.3 mm.
    cache_dir : path-like, optional
    spectra : list of Spectrum, optional
        Precomputed (:func:`spectrum`), ``[reference] + scans`` in order.

    Returns
    -------
    list of LandmarkTransfer
        One per scan, in order.
    """
    if reference.landmarks is None:
        raise InputError(reference.source, "the reference needs landmarks to transfer")
    if mode not in ("pairwise", "groupwise"):
        raise InputError("mode", f"must be 'pairwise' or 'groupwise', got {mode!r}")
    if orthonormal and mode != "groupwise":
        raise InputError("orthonormal", "applies to groupwise maps (use mode='groupwise')")
    if refine is None:
        refine = not extrinsic
    full = [reference] + list(scans)
    if spectra is None:
        spectra = [spectrum(m, k=k_basis, cache_dir=cache_dir) for m in full]
    if len(spectra) != len(full):
        raise InputError("spectra", f"needs one Spectrum per mesh ({len(full)}), got {len(spectra)}")
    meshes = [m if sp_.mesh is None else sp_.mesh for m, sp_ in zip(full, spectra)]
    names, Fs = _common(spectra, spectral_every)
    log.info("functional maps on %d common functions", len(names))
    # each reference landmark as a point on a reference triangle: carried to the scan by
    # the barycentric mean of its corners' matches (no snapping to the nearest vertex on
    # either mesh), projected back onto the scan's surface
    ref_w = meshes[0]
    _, lm_face, lm_bary = closest_points(ref_w.vertices, ref_w.faces, reference.landmarks)
    lm_corners = ref_w.faces[lm_face]
    B = [s.basis for s in spectra]

    pairwise = [pairwise_map(B[j].evals, B[j].evecs, B[j].mass, Fs[j], B[0].evals, B[0].evecs, B[0].mass,
                             Fs[0], k=k, faces_1=meshes[j].faces, faces_2=ref_w.faces)
                for j in range(1, len(meshes))]
    if mode == "groupwise":
        # The groupwise objective has no orientation term, and face descriptors are
        # symmetric: break the left/right symmetry with the reference's lateral coordinate
        # (from its landmarks), carried to every scan by its orientation-aware pairwise map,
        # and keep the latent maps near those pairwise maps (without that pull, measured on
        # 4 synthetic faces: 9.7 mm mean landmark error, 30 of 176 lateral landmarks on the
        # wrong side; with it 2.6 mm, none).
        from mmbuild.uv.placement import place

        x_ref = place(reference).apply(ref_w.vertices)[:, 0]
        x_ref = (x_ref - x_ref.mean()) / (x_ref.std() or 1.0)
        a_ref = B[0].project(x_ref)[:k]
        lateral = [x_ref] + [B[j].evecs[:, :k] @ (pairwise[j - 1].T @ a_ref) for j in range(1, len(meshes))]
        Fs_g = [np.column_stack([F] + [x] * 4) for F, x in zip(Fs, lateral)]
        coefs = [descriptor_coefficients(b.evecs, b.mass, F, k=k) for b, F in zip(B, Fs_g)]
        prior = np.stack([np.eye(k)] + [C[:k, :k] for C in pairwise])
        maps = groupwise_maps([b.evals for b in B], coefs, k=k, orthonormal=orthonormal, reference=0,
                              maps_prior=prior, maps_weight=GROUP_MAPS_WEIGHT)
        C_list = [maps.C(0, j) for j in range(1, len(meshes))]
    else:
        C_list = pairwise
    ref_colors = ref_w.vertex_colors if spectra[0].mesh is not None else _colors(reference)
    out = []
    for j, C in enumerate(C_list, start=1):
        if refine:
            big = zoom_samples is not None and max(len(B[j].evecs), len(B[0].evecs)) > zoom_samples
            r = zoomout(C, B[j].evecs, B[0].evecs, B[0].mass, step=zoom_step,
                        k_final=min(k_basis, B[j].evecs.shape[1], B[0].evecs.shape[1]),
                        n_samples=zoom_samples if big else None, faces_1=meshes[j].faces,
                        faces_2=ref_w.faces)
            C, p2p = r.C_21, r.p2p_21
        else:
            p2p = p2p_from_fmap(C, B[j].evecs[:, :C.shape[1]], B[0].evecs[:, :C.shape[0]],
                                faces_1=meshes[j].faces, faces_2=ref_w.faces)
        p2p = np.asarray(p2p, dtype=np.int64)
        v = meshes[j].vertices
        scan = full[j]
        if extrinsic:
            from mmbuild.correspond.register import register_to_scan

            reg = register_to_scan(ref_w.vertices, ref_w.faces, B[0].evecs, lm_face, lm_bary,
                                   scan.vertices, scan.faces, v[p2p], ref_colors=ref_colors,
                                   scan_colors=_colors(scan), color_weight=COLOR_WEIGHT,
                                   schedule=[q for q in REGISTER_SCHEDULE if q <= B[0].evecs.shape[1]])
            log.debug("%s: registered, rms %.2f mm, %.0f %% kept", scan.name, reg.rms, 100 * reg.kept)
            on_surface, moved = reg.landmarks, reg.vertices
            sR = reg.scale * reg.rotation
        else:
            mean = np.einsum("lc,lcd->ld", lm_bary, v[p2p[lm_corners]])
            on_surface = closest_points(scan.vertices, scan.faces, mean)[0]
            moved, sR = v[p2p], None
        # the dense point map between the full meshes: each full reference vertex goes where
        # its decimated vertex went (plus its offset, turned with the registration), then to
        # the nearest scan vertex
        if spectra[0].labels is None and spectra[j].mesh is None and not extrinsic:
            p2p_full = p2p
        else:
            lab = np.arange(reference.n_vertices) if spectra[0].labels is None else spectra[0].labels
            lab = np.where(lab < 0, 0, lab)
            pos = moved[lab]
            if sR is not None:
                pos = pos + (reference.vertices - ref_w.vertices[lab]) @ sR.T
            p2p_full = cKDTree(scan.vertices).query(pos)[1].astype(np.int64)
        ids = cKDTree(scan.vertices).query(on_surface)[1].astype(np.int64)
        out.append(LandmarkTransfer(landmarks=on_surface, vertex_ids=ids, C_rs=C, p2p_rs=p2p_full))
    return out


def register_landmarks(reference: TexturedMesh, scan: TexturedMesh, *, k_basis: int = REGISTRATION_BASIS,
                       schedule=REGISTER_ONLY_SCHEDULE, color_weight: float = REGISTER_COLOR_WEIGHT,
                       cache_dir=None, basis: Eigenbasis | None = None,
                       shape_weight: float | None = None,
                       reference_vertices: int = REGISTER_REFERENCE_VERTICES,
                       refine_appearance: bool | None = None) -> LandmarkTransfer:
    """Carry the reference's landmarks to a scan by registration alone (no functional map).

    The reference is placed on the scan by a landmark-free search over orientations
    (:func:`mmbuild.correspond.register.rigid_placement`: the scan may be in any pose and carry
    more or less than the reference), then deformed onto it, coarse to fine, in the
    reference's own Laplace–Beltrami eigenfunctions
    (:func:`mmbuild.correspond.register.register_to_scan`, with a similarity in its rigid
    stages and closest points in position and appearance). Only the reference's
    eigenbasis is needed, so a scan costs the same whatever its density; a reference of more
    than 1.5 ``reference_vertices`` is registered as its vertex-clustered copy
    (:func:`registration_reference`), so neither does the reference's. Where the rigid
    search leaves less than ``SUSPECT_OVERLAP`` of a landmarked scan on the scan, the shipped
    face is registered too, the reference is also started from its landmarks, and of the two
    registrations the one that agrees with them is kept. Last, from a reference that is a scan,
    the landmarks are moved where the scan's skin pattern matches the reference's
    (:func:`mmbuild.correspond.appearance.refine_landmarks`, ``refine_appearance``).

    Measured (examples/bench_no_landmarks.py ``--stage correspond``, 6 hard ICT scans with
    per-person painted skin): landmark error 3.8 mm from one ICT reference (functional maps
    5.4 mm) and 6.3 mm from the shipped synthetic face (maps: 54 mm, they do not survive the
    difference between the two faces' extents), about 3 s per scan. Since the smoothing went from
    1e-3 to 1e-2 (``REGISTER_SMOOTH``), two samples of 11 such scans: 4.21 -> 3.96 and 4.19 -> 3.34 mm.

    Parameters
    ----------
    reference : TexturedMesh
        With ``landmarks`` (L, 3).
    scan : TexturedMesh
    k_basis : int
        Reference eigenpairs (the schedule is capped at it).
    schedule : sequence of int
        Eigenfunctions of the displacement in successive stages.
    color_weight : float
        Millimetres per standard deviation of appearance (0: geometry only).
    cache_dir : path-like, optional
        Eigenbasis cache.
    basis : Eigenbasis, optional
        The reference's (:func:`registration_basis`: that of the mesh that stands for it),
        precomputed (with at least ``max(schedule)`` pairs, else capped).
    shape_weight : float, optional
        Millimetres per 1/50 mm^-1 of smoothed mean curvature as a further closest-point
        feature (``shape_weight`` of :func:`mmbuild.correspond.register.register_to_scan`; 0:
        none). Default: ``REGISTER_SHAPE_WEIGHT`` from a reference that is a scan (of the
        same database, so from the same source), none from the shipped synthetic face.
    refine_appearance : bool, optional
        Move the registered landmarks where the scan's appearance matches the reference's
        (:func:`mmbuild.correspond.appearance.refine_landmarks`; needs colours on both). Default:
        ``REFINE_APPEARANCE`` from a reference that is a scan, never from the shipped face.
    reference_vertices : int
        A reference of more than 1.5 times this many vertices is registered as a
        vertex-clustered copy of about this many (:func:`registration_reference`; its landmarks
        are carried as points, the point map back through the clustering).

    Returns
    -------
    LandmarkTransfer
        ``C_rs`` is ``None``; ``p2p_rs`` (n_r,) holds the scan vertex nearest each deformed
        reference vertex.
    """
    from mmbuild.correspond.register import register_to_scan, rigid_placement

    if shape_weight is None:
        shape_weight = 0.0 if reference.name == SHIPPED_REFERENCE_NAME else REGISTER_SHAPE_WEIGHT
    if refine_appearance is None:
        refine_appearance = REFINE_APPEARANCE and reference.name != SHIPPED_REFERENCE_NAME
    if reference.landmarks is None:
        raise InputError(reference.source, "the reference needs landmarks to transfer")
    work = registration_reference(reference, copy_vertices=reference_vertices)
    W = work.mesh
    if basis is None:
        basis = cached_eigenbasis(W.vertices, W.faces, k=k_basis, cache_dir=cache_dir)
    elif basis.evecs.shape[0] != W.n_vertices:
        raise InputError("basis", f"has {basis.evecs.shape[0]} rows, but the reference is registered as a mesh of "
                                  f"{W.n_vertices} vertices (use registration_basis(reference))")
    from mmbuild.geometry.procrustes import procrustes

    placed = rigid_placement(W.vertices, W.faces, scan.vertices, scan.faces)
    log.debug("%s: reference placed, score %.2f mm, overlap %.2f", scan.name, placed.score, placed.overlap)
    starts, guess = [placed.transform], None
    if placed.overlap < SUSPECT_OVERLAP and reference.name != SHIPPED_REFERENCE_NAME:
        # a doubtful placement (little of the reference lies on the scan): a second start from
        # where the shipped face, registered the same way, puts the landmarks
        guess = register_landmarks(shipped_reference(), scan, basis=_shipped_basis(),
                                   color_weight=color_weight).landmarks
        starts.append(procrustes(reference.landmarks, guess, scale=True))
    _, lm_face, lm_bary = closest_points(W.vertices, W.faces, W.landmarks)
    K = basis.evecs.shape[1]
    # (no appearance term: the scan's colours are not sampled)
    scan_colors = _colors(scan) if color_weight > 0 else None
    regs = [register_to_scan(W.vertices, W.faces, basis.evecs, lm_face, lm_bary, scan.vertices,
                             scan.faces, st.apply(W.vertices),
                             schedule=[q for q in schedule if q <= K] or [K], scale=True,
                             smooth=REGISTER_SMOOTH, ref_colors=work.colors, scan_colors=scan_colors,
                             color_weight=color_weight, shape_weight=shape_weight, similarity=REGISTER_SIMILARITY)
            for st in starts]
    # of the two, the one whose landmarks agree with the shipped face's
    reg = regs[0] if guess is None else min(
        regs, key=lambda r: float(np.linalg.norm(r.landmarks - guess, axis=1).mean()))
    if guess is not None:
        log.info("%s: doubtful placement (overlap %.2f); %s start kept", scan.name, placed.overlap,
                 "the shipped face's" if reg is regs[-1] else "its own")
    log.debug("%s: registered, rms %.2f mm, %.0f %% kept", scan.name, reg.rms, 100 * reg.kept)
    Y = reg.vertices
    if work.labels is not None:
        # each reference vertex: its cluster's deformed place plus its offset from the cluster,
        # turned and scaled with the registration's similarity
        lab = work.labels
        off = np.asarray(reference.vertices, dtype=np.float64) - W.vertices[lab]
        Y = Y[lab] + reg.scale * off @ np.asarray(reg.rotation).T
    landmarks = reg.landmarks
    if refine_appearance and scan_colors is not None and work.colors is not None:
        landmarks = _appearance_refined(W.vertices, work.colors, W.landmarks, reg.vertices, scan, scan_colors,
                                        landmarks)
    tree = cKDTree(scan.vertices)
    p2p = tree.query(Y)[1].astype(np.int64)
    ids = tree.query(landmarks)[1].astype(np.int64)
    return LandmarkTransfer(landmarks=landmarks, vertex_ids=ids, C_rs=None, p2p_rs=p2p)


def _appearance_refined(ref_vertices, ref_colors, ref_landmarks, deformed, scan: TexturedMesh, scan_colors,
                        landmarks) -> np.ndarray:
    """:func:`mmbuild.correspond.appearance.refine_landmarks` of ``landmarks`` on ``scan`` (logged)."""
    from mmbuild.correspond.appearance import refine_landmarks

    fine = refine_landmarks(ref_vertices, ref_colors, ref_landmarks, deformed, scan.vertices, scan.faces,
                            scan_colors, landmarks)
    log.debug("%s: %d landmarks refined by appearance, median shift %.1f mm", scan.name, int(fine.moved.sum()),
              float(np.median(fine.shift[fine.moved])) if fine.moved.any() else 0.0)
    return fine.landmarks


def refine_transfer(reference: TexturedMesh, scan: TexturedMesh, tr: LandmarkTransfer) -> LandmarkTransfer:
    """A functional-map transfer's landmarks refined by local appearance
    (:func:`mmbuild.correspond.appearance.refine_landmarks`), the reference carried onto the scan
    by the transfer's point map ``tr.p2p_rs``.

    The maps' landmarks are further off than a registration's, and their error is as smooth: on
    hard ICT-FaceKit samples (``examples/bench_no_landmarks.py`` seeds 12 and 13, scan 0 mapped
    pairwise onto five others each) 5.26 -> 4.09 and 5.02 -> 3.90 mm (brows 5.4 -> 3.3, eyes 8.4
    -> 6.1 and 5.2 -> 3.9 mm) for 0.2-0.4 s a scan.

    Parameters
    ----------
    reference : TexturedMesh
        With ``landmarks`` and a texture or vertex colours.
    scan : TexturedMesh
    tr : LandmarkTransfer
        From ``reference`` to ``scan``; ``tr.p2p_rs`` of shape ``(reference.n_vertices,)``.

    Returns
    -------
    LandmarkTransfer
        ``tr`` with the refined ``landmarks`` and their ``vertex_ids`` (the map unchanged);
        ``tr`` itself where either mesh has no colours.
    """
    if reference.landmarks is None:
        raise InputError(reference.source, "the reference needs landmarks to refine")
    p2p = np.asarray(tr.p2p_rs, dtype=np.int64)
    if p2p.shape != (reference.n_vertices,):
        raise InputError("tr.p2p_rs", f"must have shape ({reference.n_vertices},) (one scan vertex per reference "
                                      f"vertex), got {p2p.shape}")
    ref_colors, scan_colors = _colors(reference), _colors(scan)
    if ref_colors is None or scan_colors is None:
        return tr
    lm = _appearance_refined(reference.vertices, ref_colors, reference.landmarks, scan.vertices[p2p], scan,
                             scan_colors, tr.landmarks)
    ids = cKDTree(scan.vertices).query(lm)[1].astype(np.int64)
    return dataclasses.replace(tr, landmarks=lm, vertex_ids=ids)


def registration_departure(reference: TexturedMesh, scan: TexturedMesh, tr: LandmarkTransfer, *,
                           radius: float = 30.0) -> float:
    """How far a registration had to bend the reference: the RMS distance (mm) between the
    reference's vertices within ``radius`` mm of its landmarks, moved by their best similarity,
    and the scan vertices they were matched to (``tr.p2p_rs``). Small when the two faces are
    alike up to pose and size."""
    from mmbuild.geometry.procrustes import procrustes

    X = np.asarray(reference.vertices, dtype=np.float64)
    near = cKDTree(np.asarray(reference.landmarks, dtype=np.float64)).query(X)[0] < radius
    if near.sum() < 10:
        raise InputError(reference.source, f"fewer than 10 vertices within {radius} mm of its landmarks")
    Y = np.asarray(scan.vertices, dtype=np.float64)[np.asarray(tr.p2p_rs)[near]]
    R, s, t = procrustes(X[near], Y, scale=True)
    return float(np.sqrt(np.mean(np.sum((s * X[near] @ R.T + t - Y) ** 2, axis=1))))


@dataclass(frozen=True, eq=False)
class SteppingStone:
    """The choice of :func:`stepping_stone`.

    Attributes
    ----------
    used : bool
        The stone is the reference of the other scans (else the shipped face is).
    reference : TexturedMesh
        That reference (the stone, or :func:`shipped_reference`).
    second : LandmarkTransfer
        The second scan's landmarks from ``reference``.
    departure_shipped, departure_stone : float
        :func:`registration_departure` onto the second scan from the shipped face and from the
        stone (mm).
    """

    used: bool
    reference: TexturedMesh
    second: LandmarkTransfer
    departure_shipped: float
    departure_stone: float


def stepping_stone(stone: TexturedMesh, second: TexturedMesh, *, cache_dir=None,
                   color_weight: float = REGISTER_COLOR_WEIGHT, shape_weight: float | None = None,
                   refine_appearance: bool | None = None) -> SteppingStone:
    """With no landmarked scan: is a scan landmarked from the shipped face (the stone) a better
    reference for the other scans than the shipped face itself?

    Both are registered onto a second scan (:func:`register_landmarks`); the one whose
    registration bends less (:func:`registration_departure`) wins, and its registration is the
    second scan's result, so the choice costs one registration beyond the two scans' own. See
    ``STEPPING_STONE_MIN`` for the measurements.

    Parameters
    ----------
    stone : TexturedMesh
        A scan with the landmarks the shipped face gave it (``register_landmarks(shipped_reference(), scan)``).
    second : TexturedMesh
        Another scan (its landmarks, if any, are not used).
    cache_dir : path-like, optional
        Eigenbasis cache.
    color_weight : float
        As :func:`register_landmarks`, for both registrations.
    shape_weight : float, optional
        As :func:`register_landmarks`, for the stone's registration (the shipped face's has
        none: its curvature is a synthetic face's, no scanner's).
    refine_appearance : bool, optional
        As :func:`register_landmarks`, for the stone's registration (the shipped face's is never
        refined). Neither changes the choice, which compares the point maps.

    Returns
    -------
    SteppingStone
    """
    if stone.landmarks is None:
        raise InputError(stone.source, "the stone needs the landmarks the shipped face gave it")
    from concurrent.futures import ThreadPoolExecutor

    from threadpoolctl import threadpool_limits

    shipped = shipped_reference()
    second = second.replace(landmarks=None)
    ship_basis = registration_basis(shipped, cache_dir=cache_dir)
    # the stone's eigenpairs and registration beside the shipped face's registration, a core each
    with threadpool_limits(1), ThreadPoolExecutor(1, thread_name_prefix="mmbuild-stone") as pool:
        from_stone = pool.submit(register_landmarks, stone, second, cache_dir=cache_dir, color_weight=color_weight,
                                 shape_weight=shape_weight, refine_appearance=refine_appearance)
        tr_ship = register_landmarks(shipped, second, basis=ship_basis, color_weight=color_weight)
        tr_stone = from_stone.result()
    d_ship = registration_departure(shipped, second, tr_ship)
    d_stone = registration_departure(stone, second, tr_stone)
    used = bool(d_stone < d_ship)
    return SteppingStone(used=used, reference=stone if used else shipped, second=tr_stone if used else tr_ship,
                         departure_shipped=d_ship, departure_stone=d_stone)


def try_stepping_stone(stone: TexturedMesh, load_second, second_name: str, *, cache_dir=None,
                       color_weight: float = REGISTER_COLOR_WEIGHT, shape_weight: float | None = None,
                       refine_appearance: bool | None = None) -> SteppingStone | None:
    """:func:`stepping_stone` onto the scan that ``load_second()`` loads, the choice logged; a
    second scan that fails to load or register (:data:`mmbuild.errors.SCAN_FAULTS`) is logged
    and answered by ``None`` (the shipped face is the reference of every scan).

    Parameters
    ----------
    stone : TexturedMesh
        As :func:`stepping_stone`.
    load_second : callable
        ``load_second() -> TexturedMesh``, the second scan.
    second_name : str
        Its name, for the log.
    cache_dir, color_weight, shape_weight, refine_appearance
        As :func:`stepping_stone`.

    Returns
    -------
    SteppingStone or None
    """
    try:
        st = stepping_stone(stone, load_second(), cache_dir=cache_dir, color_weight=color_weight,
                            shape_weight=shape_weight, refine_appearance=refine_appearance)
    except SCAN_FAULTS as exc:
        log.warning("stepping stone %s not tried (%s: %s): the shipped reference for every scan", stone.name,
                    second_name, exc)
        return None
    log.info("registration departure onto %s: %.2f mm from the shipped reference, %.2f mm from %s: %s", second_name,
             st.departure_shipped, st.departure_stone, stone.name,
             f"{stone.name} is the reference of the others" if st.used else "the shipped reference for every scan")
    return st


def transfer_to_each(reference: TexturedMesh, items: list, load, *, k: int = 30, mode: str = "pairwise",
                     orthonormal: bool = False, refine: bool = True, extrinsic: bool = False, gmds: bool = False,
                     cache_dir=None, progress=None, engine=None, on_fault=None,
                     color_weight: float = REGISTER_COLOR_WEIGHT, shape_weight: float | None = None,
                     reference_vertices: int = REGISTER_REFERENCE_VERTICES,
                     refine_appearance: bool | None = None) -> list:
    """:func:`transfer_landmarks` from ``reference`` to a collection of scans, one bad scan
    recorded and skipped.

    Parameters
    ----------
    reference : TexturedMesh
        With ``landmarks``.
    items : list
        One entry per scan (any picklable object: a path, a scan record); ``load(item)``
        returns its checked :class:`TexturedMesh`.
    load : callable
    k, mode, orthonormal, refine, extrinsic
        As :func:`transfer_landmarks` (``mode="groupwise"`` maps the whole collection at once);
        ``mode="register"``: :func:`register_landmarks` instead of functional maps (a task per
        scan).
    gmds : bool
        Refine each pairwise transfer by GMDS (:func:`gmds_refined`).
    cache_dir : path-like, optional
        Eigenbasis cache of :func:`spectrum`.
    progress : callable, optional
        ``progress(iterable, desc=...)`` (a progress bar), or ``None``.
    engine : mmbuild.engine.LocalEngine or DaskEngine, optional
        Where the per-scan work runs (pairwise: a task per scan, loading, spectrum and map;
        groupwise: a task per spectrum, then the maps here).
    on_fault : callable, optional
        ``on_fault(item, exc)`` for a scan that cannot be loaded or mapped (one of
        :data:`mmbuild.errors.SCAN_FAULTS`); without it the error is raised.
    color_weight, shape_weight, reference_vertices
        As :func:`register_landmarks` (``mode="register"`` only); ``shape_weight`` applies to a
        reference that is a scan (the shipped face's registrations never use it).
    refine_appearance : bool, optional
        Refine the landmarks by local appearance: in :func:`register_landmarks`, or after the
        maps (and GMDS) by :func:`refine_transfer`. Default: ``REFINE_APPEARANCE`` from a reference
        that is a scan; never from the shipped face.

    Returns
    -------
    list of (item, LandmarkTransfer)
        For the scans that succeeded, in order.
    """
    from functools import partial

    from mmbuild.engine import LocalEngine

    eng = engine or LocalEngine(progress)

    def fault(item, exc):
        if on_fault is None:
            raise exc
        on_fault(item, exc)

    def per_scan(step, desc, threaded=False):
        done = []
        for item, out in zip(items, eng.try_map(step, items, desc=desc, threaded=threaded)):
            if out.ok:
                done.append((item, out.value))
            else:
                fault(item, out.error)
        return done

    shipped = reference.name == SHIPPED_REFERENCE_NAME
    appearance = (REFINE_APPEARANCE if refine_appearance is None else bool(refine_appearance)) and not shipped
    if mode == "register":
        basis = registration_basis(reference, cache_dir=cache_dir, copy_vertices=reference_vertices)
        knobs = {"color_weight": color_weight, "shape_weight": None if shipped else shape_weight,  # (its own: none)
                 "reference_vertices": reference_vertices, "refine_appearance": appearance}
        # (thread-safe, and NumPy and k-d tree queries release Python's lock: a scan per core)
        return per_scan(partial(_register_one, reference, basis, load, knobs), "correspond: registration",
                        threaded=True)
    ref_spec = spectrum(reference, cache_dir=cache_dir)
    if mode == "groupwise":
        loaded = eng.try_map(partial(_load_with_spectrum, load, cache_dir), items, desc="correspond: spectra")
        ok = []
        for item, out in zip(items, loaded):
            if out.ok:
                ok.append((item, *out.value))
            else:
                fault(item, out.error)
        if not ok:
            return []
        transfers = transfer_landmarks(reference, [m for _, m, _ in ok], k=k, mode="groupwise",
                                       orthonormal=orthonormal, refine=refine, extrinsic=extrinsic,
                                       spectra=[ref_spec] + [sp for _, _, sp in ok])
        if not appearance:
            return [(item, tr) for (item, _, _), tr in zip(ok, transfers)]
        done = []
        for (item, m, _), tr in zip(ok, transfers):
            try:
                done.append((item, refine_transfer(reference, m, tr)))
            except SCAN_FAULTS as exc:
                fault(item, exc)
        return done
    return per_scan(partial(_transfer_one, reference, ref_spec, load, cache_dir, k, refine, extrinsic, gmds,
                            appearance), "correspond: maps")


def _register_one(reference, basis, load, knobs, item):
    return register_landmarks(reference, load(item), basis=basis, **knobs)


def _load_with_spectrum(load, cache_dir, item):
    m = load(item)
    return m, spectrum(m, cache_dir=cache_dir)


def _transfer_one(reference, ref_spec, load, cache_dir, k, refine, extrinsic, gmds, appearance, item):
    m, sp = _load_with_spectrum(load, cache_dir, item)
    tr = transfer_landmarks(reference, [m], k=k, refine=refine, extrinsic=extrinsic, spectra=[ref_spec, sp])[0]
    if gmds:
        tr = gmds_refined(reference, m, tr)
    return refine_transfer(reference, m, tr) if appearance else tr


def gmds_refined(reference: TexturedMesh, scan: TexturedMesh, tr: "LandmarkTransfer", **kw) -> "LandmarkTransfer":
    """A functional-map transfer refined by GMDS (:func:`mmbuild.correspond.gmds.gmds_landmarks`),
    started from the functional map's point map (or, where that map lives on decimated meshes,
    from the rigid motion carrying the reference's landmarks onto the transferred ones)."""
    from mmbuild.correspond.gmds import gmds_landmarks
    from mmbuild.geometry.procrustes import procrustes

    if tr.p2p_rs.shape == (reference.n_vertices,):
        start = np.asarray(scan.vertices)[tr.p2p_rs]
    else:
        start = procrustes(reference.landmarks, tr.landmarks, scale=False).apply(reference.vertices)
    lm = gmds_landmarks(reference, scan.replace(landmarks=None), start=start, **kw)
    ids = cKDTree(scan.vertices).query(lm)[1].astype(np.int64)
    return dataclasses.replace(tr, landmarks=lm, vertex_ids=ids)
