"""Landmarks for scans that have none, through functional maps ("Functional Faces").

Every scan gets a Laplace–Beltrami basis (cached on disk) and the face-specific
candidate functions of :func:`mmbuild.functions.candidate_functions` (curvature,
shape index, boundary distance, HKS, WKS, texture colour and ICA channels...). A
functional map from each scan to a landmarked reference — pairwise (equation 8
with the orientation-preserving term, so left and right are never swapped) or
groupwise over the whole collection (equations 2 and 5: every cycle is the
identity by construction), optionally orthonormal — is converted to a point map
by nearest neighbours in the spectral embedding and refined by ZoomOut. The
reference's landmarks are then carried to every scan; :mod:`mmbuild.pipeline`
uses them exactly like hand-placed landmarks.

Directions follow :mod:`mmbuild.fmaps`: ``C_rs`` maps functions on scan ``s`` to
functions on the reference ``r``; ``p2p_rs[i]`` is the vertex of scan ``s``
matched to vertex ``i`` of the reference.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mmbuild.fmaps import descriptor_coefficients, groupwise_maps, p2p_from_fmap, pairwise_map, zoomout
from mmbuild.functions import candidate_functions
from mmbuild.laplacian import Eigenbasis, cached_eigenbasis
from mmbuild.mesh import InputError, TexturedMesh, closest_points

__all__ = ["Spectrum", "spectrum", "LandmarkTransfer", "transfer_landmarks"]

log = logging.getLogger(__name__)

#: Every n-th HKS time and WKS energy used by the maps (see ``transfer_landmarks``).
SPECTRAL_EVERY = (3, 10)

#: Pull of the groupwise maps towards the orientation-aware pairwise maps (see
#: :func:`mmbuild.fmaps.groupwise_maps` ``maps_prior``).
GROUP_MAPS_WEIGHT = 0.01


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
    """

    basis: Eigenbasis
    F: np.ndarray
    names: list


def spectrum(mesh: TexturedMesh, *, k: int = 60, cache_dir=None, use_texture: bool = True) -> Spectrum:
    """Basis and candidate functions of a scan (landmarks are not used, so a landmarked
    reference and unlandmarked scans get the same functions).

    Parameters
    ----------
    mesh : TexturedMesh
    k : int
        Eigenpairs (the maps use the first 30; ZoomOut grows towards ``k``).
    cache_dir : path-like, optional
        Eigenbasis cache (see :func:`mmbuild.laplacian.cached_eigenbasis`).
    use_texture : bool

    Returns
    -------
    Spectrum
    """
    basis = cached_eigenbasis(mesh.vertices, mesh.faces, k=k, cache_dir=cache_dir)
    names, F = candidate_functions(mesh.replace(landmarks=None), basis, use_texture=use_texture)
    return Spectrum(basis=basis, F=F, names=list(names))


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
        The scan vertex matched to the reference vertex nearest each landmark.
    C_rs : (k, k) float64
        Functional map: functions on the scan -> functions on the reference.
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
                       cache_dir=None, spectra: list | None = None) -> list:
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
        ZoomOut refinement of each map (default: on). Measured on synthetic faces:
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
    cache_dir : path-like, optional
    spectra : list of Spectrum, optional
        Precomputed, ``[reference] + scans`` in order.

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
        refine = True
    meshes = [reference] + list(scans)
    if spectra is None:
        spectra = [spectrum(m, k=k_basis, cache_dir=cache_dir) for m in meshes]
    names, Fs = _common(spectra, spectral_every)
    log.info("functional maps on %d common functions", len(names))
    # each reference landmark as a point on a reference triangle: carried to the scan by
    # the barycentric mean of its corners' matches (no snapping to the nearest vertex on
    # either mesh), projected back onto the scan's surface
    _, lm_face, lm_bary = closest_points(reference.vertices, reference.faces, reference.landmarks)
    lm_corners = reference.faces[lm_face]
    lm_ref = lm_corners[np.arange(len(lm_face)), np.argmax(lm_bary, axis=1)]
    B = [s.basis for s in spectra]

    pairwise = [pairwise_map(B[j].evals, B[j].evecs, B[j].mass, Fs[j], B[0].evals, B[0].evecs, B[0].mass,
                             Fs[0], k=k, faces_1=meshes[j].faces, faces_2=reference.faces)
                for j in range(1, len(meshes))]
    if mode == "groupwise":
        # The groupwise objective has no orientation term, and face descriptors are
        # symmetric: break the left/right symmetry with the reference's lateral coordinate
        # (from its landmarks), carried to every scan by its orientation-aware pairwise map,
        # and keep the latent maps near those pairwise maps (without that pull, measured on
        # 4 synthetic faces: 9.7 mm mean landmark error, 30 of 176 lateral landmarks on the
        # wrong side; with it 2.6 mm, none).
        from mmbuild.placement import place

        x_ref = place(reference).apply(reference.vertices)[:, 0]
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
    out = []
    for j, C in enumerate(C_list, start=1):
        if refine:
            big = zoom_samples is not None and max(len(B[j].evecs), len(B[0].evecs)) > zoom_samples
            r = zoomout(C, B[j].evecs, B[0].evecs, B[0].mass, step=zoom_step,
                        k_final=min(k_basis, B[j].evecs.shape[1], B[0].evecs.shape[1]),
                        n_samples=zoom_samples if big else None, faces_1=meshes[j].faces,
                        faces_2=meshes[0].faces)
            C, p2p = r.C_21, r.p2p_21
        else:
            p2p = p2p_from_fmap(C, B[j].evecs[:, :C.shape[1]], B[0].evecs[:, :C.shape[0]],
                                faces_1=meshes[j].faces, faces_2=meshes[0].faces)
        ids = np.asarray(p2p[lm_ref], dtype=np.int64)
        v = meshes[j].vertices
        mean = np.einsum("lc,lcd->ld", lm_bary, v[p2p[lm_corners]])
        on_surface = closest_points(v, meshes[j].faces, mean)[0]
        out.append(LandmarkTransfer(landmarks=on_surface, vertex_ids=ids, C_rs=C,
                                    p2p_rs=np.asarray(p2p, dtype=np.int64)))
    return out
