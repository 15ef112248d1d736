"""Texture feature matches between scans of one person, filtered by functional maps.

"Functional Faces", section 5: a high-resolution texture gives many local features
(SIFT) that survive a change of expression, but greedy descriptor matching between two
non-rigidly deformed faces gives no geometric check. The functional map ``C_21``
between the two meshes supplies one (equation 9): a match of vertex ``x`` of mesh 1
with vertex ``y`` of mesh 2 is reliable when ``||C_21 Phi_x - Phi_y|| < eps``. Matches
are also required to be mutual nearest neighbours in descriptor space (plus Lowe's
ratio test) and, over three scans, to close every 3-cycle.

The steps here:

* :func:`sift_features` / :func:`match_descriptors` / :func:`sift_matches`: SIFT on
  the 8-bit grey UV textures inside the (eroded) masks, mutual nearest neighbours with
  the ratio test;
* :func:`pixels_to_vertices`: a UV pixel to the nearest vertex of the face that covers
  it (through the scan's :class:`~mmbuild.uv.rasterise.Rasterisation`);
* :func:`filter_matches`: equation 9 (:func:`mmbuild.correspond.fmaps.filters.fmap_distance_test`);
* :func:`three_cycle_filter`: the 3-cycle check (:func:`mmbuild.correspond.fmaps.filters.cycle_consistent`);
* :func:`reliable_matches`: all of it for one pair, as :class:`FeatureMatches` -- extra
  control points for the thin-plate spline of :mod:`mmbuild.align.tps`.

Coordinates
-----------
Pixel positions follow :mod:`mmbuild.align.tps` (and OpenCV): ``(x, y)`` = (column, row),
pixel centres at integers, in each scan's own UV image. For the positions of two
scans to be comparable both must be unwrapped with the same
:class:`~mmbuild.uv.layout.UVLayout` (e.g. :func:`mmbuild.build.pipeline.reference_layout`).

Directions follow :mod:`mmbuild.correspond.fmaps`: ``C_21`` (k2, k1) carries coefficients of
functions on mesh 1 to mesh 2 (what :func:`mmbuild.correspond.fmaps.pairwise.pairwise_map` returns for
``(mesh 1, mesh 2)``, and ``LandmarkTransfer.C_rs`` with mesh 2 as the reference).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np

from mmbuild.correspond.fmaps.filters import CycleCheck, cycle_consistent, fmap_distance_test
from mmbuild.errors import InputError
from mmbuild.mesh import TexturedMesh
from mmbuild.uv.scan import UVImages

__all__ = ["FeatureMatches", "sift_features", "match_descriptors", "sift_matches",
           "pixels_to_vertices", "filter_matches", "three_cycle_filter", "reliable_matches"]

log = logging.getLogger(__name__)

_LUMA = np.array([0.299, 0.587, 0.114])


# --------------------------------------------------------------------------------------
# SIFT in UV space
# --------------------------------------------------------------------------------------

def _grey8(name: str, texture) -> np.ndarray:
    """(H, W) or (H, W, C) float [0, 1] (NaN allowed) -> (H, W) uint8 grey."""
    t = np.asarray(texture)
    if t.ndim == 3 and t.shape[2] == 1:
        t = t[:, :, 0]
    if t.ndim == 3:
        if t.shape[2] < 3:
            raise InputError(name, f"must have shape (H, W), (H, W, 1) or (H, W, >=3), got {t.shape}")
        g = t[:, :, :3].astype(np.float64) @ _LUMA
    elif t.ndim == 2:
        g = t.astype(np.float64)
    else:
        raise InputError(name, f"must have shape (H, W) or (H, W, C), got {t.shape}")
    if t.dtype == np.uint8:
        return np.ascontiguousarray(np.round(g).clip(0, 255).astype(np.uint8))
    g = np.nan_to_num(g, nan=0.0, posinf=1.0, neginf=0.0)
    return np.round(np.clip(g, 0.0, 1.0) * 255.0).astype(np.uint8)


def _mask(name: str, mask, shape) -> np.ndarray:
    m = np.asarray(mask)
    if m.shape != tuple(shape):
        raise InputError(name, f"must have the texture's shape {tuple(shape)}, got {m.shape}")
    return m.astype(bool)


def sift_features(texture: np.ndarray, mask: np.ndarray, *, max_features: int = 4000, erode: int = 3,
                  contrast_threshold: float = 0.02, edge_threshold: float = 10.0):
    """SIFT keypoints and descriptors of a UV texture, inside its mask.

    Parameters
    ----------
    texture : (H, W, C) float [0, 1] (NaN outside the mask allowed), (H, W) or uint8
        Converted to 8-bit grey (Rec. 601 luma of the first three channels).
    mask : (H, W) bool
        Covered pixels. It is eroded by ``erode`` px first, so no feature sees the
        edge of the unwrapped face (the edge differs between scans).
    max_features : int
        Keep at most this many of the strongest keypoints (0 = all).
    erode : int
        Mask erosion radius in pixels (>= 0).
    contrast_threshold, edge_threshold : float
        OpenCV SIFT's peak-response and edge-response thresholds (section 5 relaxes
        the first to get more, noisier matches).

    Returns
    -------
    points : (q, 2) float64
        Keypoint positions, ``(x, y)`` pixel coordinates.
    descriptors : (q, 128) float32
    """
    grey = _grey8("texture", texture)
    m = _mask("mask", mask, grey.shape)
    if int(max_features) < 0:
        raise InputError("max_features", f"must be >= 0, got {max_features!r}")
    if int(erode) < 0:
        raise InputError("erode", f"must be >= 0, got {erode!r}")
    m8 = m.astype(np.uint8) * 255
    if erode > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(erode) + 1, 2 * int(erode) + 1))
        m8 = cv2.erode(m8, kernel, borderValue=0)
    sift = cv2.SIFT_create(nfeatures=int(max_features), contrastThreshold=float(contrast_threshold),
                           edgeThreshold=float(edge_threshold))
    kps, desc = sift.detectAndCompute(grey, m8)
    if not kps:
        return np.zeros((0, 2)), np.zeros((0, 128), dtype=np.float32)
    pts = np.array([kp.pt for kp in kps], dtype=np.float64)
    return pts, np.asarray(desc, dtype=np.float32)


def _two_nearest(q: np.ndarray, ref: np.ndarray):
    """Indices of the nearest row of ``ref`` to each row of ``q`` and the ratio of the
    nearest to the second-nearest Euclidean distance (0 when ``ref`` has one row)."""
    # squared distances in chunks (q x ref float64 can be large)
    idx = np.empty(len(q), dtype=np.int64)
    ratio = np.zeros(len(q))
    rr = np.einsum("ij,ij->i", ref, ref)
    for s in range(0, len(q), 2048):
        a = q[s:s + 2048]
        d2 = np.einsum("ij,ij->i", a, a)[:, None] + rr[None, :] - 2.0 * (a @ ref.T)
        np.maximum(d2, 0.0, out=d2)
        if ref.shape[0] == 1:
            idx[s:s + len(a)] = 0
            continue
        two = np.argpartition(d2, 1, axis=1)[:, :2]
        dd = np.take_along_axis(d2, two, axis=1)
        swap = dd[:, 1] < dd[:, 0]
        two[swap] = two[swap][:, ::-1]
        dd[swap] = dd[swap][:, ::-1]
        idx[s:s + len(a)] = two[:, 0]
        d_1, d_2 = np.sqrt(dd[:, 0]), np.sqrt(dd[:, 1])
        # two equally near (e.g. identical) descriptors are ambiguous: ratio 1
        ratio[s:s + len(a)] = np.divide(d_1, d_2, out=np.ones_like(d_1), where=d_2 > 0)
    return idx, ratio


def match_descriptors(desc_1: np.ndarray, desc_2: np.ndarray, *, ratio: float = 0.8):
    """Mutual nearest-neighbour descriptor matches that pass Lowe's ratio test.

    A pair ``(i, j)`` is returned when ``j`` is the nearest descriptor of set 2 to ``i``,
    ``i`` the nearest of set 1 to ``j``, and in both directions the nearest distance is
    below ``ratio`` times the second-nearest.

    Parameters
    ----------
    desc_1 : (q1, d) float
    desc_2 : (q2, d) float
    ratio : float
        In (0, 1]; 1 disables the ratio test.

    Returns
    -------
    idx_1, idx_2 : (p,) int64
        Matched rows, ordered by ``idx_1``.
    """
    d1 = np.asarray(desc_1, dtype=np.float64)
    d2 = np.asarray(desc_2, dtype=np.float64)
    if d1.ndim != 2 or d2.ndim != 2 or d1.shape[1] != d2.shape[1]:
        raise InputError("desc_2", f"descriptor sets must be (q1, d) and (q2, d), got {d1.shape} and {d2.shape}")
    if not 0.0 < float(ratio) <= 1.0:
        raise InputError("ratio", f"must lie in (0, 1], got {ratio!r}")
    if len(d1) == 0 or len(d2) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    nn12, r12 = _two_nearest(d1, d2)
    nn21, r21 = _two_nearest(d2, d1)
    i1 = np.arange(len(d1))
    ok = nn21[nn12] == i1
    if ratio < 1.0:
        ok &= (r12 < ratio) & (r21[nn12] < ratio)
    return i1[ok].astype(np.int64), nn12[ok].astype(np.int64)


def sift_matches(texture_1: np.ndarray, mask_1: np.ndarray, texture_2: np.ndarray, mask_2: np.ndarray, *,
                 ratio: float = 0.8, max_features: int = 4000, erode: int = 3,
                 contrast_threshold: float = 0.02):
    """Tentative SIFT matches between two UV textures (mutual NN + ratio test).

    Parameters
    ----------
    texture_1, texture_2 : (H, W, C) float [0, 1] or (H, W)
        UV textures (e.g. :attr:`UVImages.texture`); sizes may differ.
    mask_1, mask_2 : (H, W) bool
        Their covered pixels.
    ratio, max_features, erode, contrast_threshold
        See :func:`match_descriptors` and :func:`sift_features`.

    Returns
    -------
    pix_1, pix_2 : (p, 2) float64
        Matched keypoint positions, ``(x, y)`` pixel coordinates in each image.
    """
    p1, d1 = sift_features(texture_1, mask_1, max_features=max_features, erode=erode,
                           contrast_threshold=contrast_threshold)
    p2, d2 = sift_features(texture_2, mask_2, max_features=max_features, erode=erode,
                           contrast_threshold=contrast_threshold)
    i1, i2 = match_descriptors(d1, d2, ratio=ratio)
    log.debug("SIFT: %d and %d keypoints, %d mutual ratio-test matches", len(p1), len(p2), len(i1))
    return p1[i1], p2[i2]


# --------------------------------------------------------------------------------------
# pixels -> vertices
# --------------------------------------------------------------------------------------

def _pixels(name: str, pix) -> np.ndarray:
    p = np.asarray(pix, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise InputError(name, f"must have shape (p, 2) (x, y pixel coordinates), got {p.shape}")
    return p


def pixels_to_vertices(images: UVImages, pix: np.ndarray, faces: np.ndarray):
    """The mesh vertex under each UV pixel position.

    The position is rounded to the nearest pixel; the face covering that pixel (from
    ``images.raster``) gives the vertex: the corner with the largest barycentric
    coordinate, i.e. the nearest vertex of the covering face.

    Parameters
    ----------
    images : UVImages
        With ``raster`` (as :func:`~mmbuild.uv.scan.unwrap_scan` returns it).
    pix : (p, 2) float
        ``(x, y)`` pixel coordinates.
    faces : (m, 3) int64
        The mesh faces the rasterisation refers to.

    Returns
    -------
    vertex_ids : (p,) int64
        ``-1`` where not valid.
    valid : (p,) bool
        The position lies inside the image on a covered pixel.
    """
    if images.raster is None:
        raise InputError("images", "has no rasterisation (raster is None; images loaded from disk "
                                   "have none: unwrap the scan again)")
    p = _pixels("pix", pix)
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise InputError("faces", f"must be an (m, 3) integer array, got {f.shape} {f.dtype}")
    fid_img, bary = images.raster.face_id, images.raster.bary
    h, w = fid_img.shape
    if fid_img.size and int(fid_img.max()) >= f.shape[0]:
        raise InputError("faces", f"has {f.shape[0]} rows but the rasterisation refers to face "
                                  f"{int(fid_img.max())}")
    finite = np.isfinite(p).all(axis=1)
    col = np.full(len(p), -1, dtype=np.int64)
    row = np.full(len(p), -1, dtype=np.int64)
    col[finite] = np.floor(p[finite, 0] + 0.5).astype(np.int64)
    row[finite] = np.floor(p[finite, 1] + 0.5).astype(np.int64)
    valid = finite & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    fid = np.full(len(p), -1, dtype=np.int64)
    fid[valid] = fid_img[row[valid], col[valid]]
    valid &= fid >= 0
    vid = np.full(len(p), -1, dtype=np.int64)
    corner = np.argmax(bary[row[valid], col[valid]], axis=1)
    vid[valid] = f[fid[valid], corner]
    return vid, valid


# --------------------------------------------------------------------------------------
# filters
# --------------------------------------------------------------------------------------

def filter_matches(C_21: np.ndarray, evecs_1: np.ndarray, evecs_2: np.ndarray, v_1: np.ndarray,
                   v_2: np.ndarray, *, eps: float | None = None, eps_rel: float = 0.5) -> np.ndarray:
    """Equation 9: keep the matches that the functional map agrees with.

    Parameters
    ----------
    C_21 : (k2, k1) float64
        Functions on mesh 1 -> functions on mesh 2.
    evecs_1 : (n1, >= k1) float64
    evecs_2 : (n2, >= k2) float64
    v_1, v_2 : (p,) int64
        Matched vertices.
    eps, eps_rel : float
        Threshold, see :func:`mmbuild.correspond.fmaps.filters.fmap_distance_test` (the default accepts
        matches within roughly 6-10 mm of where the map sends the feature).

    Returns
    -------
    (p,) bool
    """
    return fmap_distance_test(C_21, evecs_1, evecs_2, v_1, v_2, eps=eps, eps_rel=eps_rel).keep


def _pair(m):
    if isinstance(m, FeatureMatches):
        return m.v_1, m.v_2
    return m


def three_cycle_filter(matches_12, matches_23, matches_13, *, vertices_3: np.ndarray | None = None,
                       tol: float = 0.0) -> CycleCheck:
    """Keep the feature matches of three scans that close a 3-cycle (section 5).

    A match of scan 1 with scan 2 survives when the scan-2 vertex is matched to a
    vertex of scan 3 that scan 1's vertex is also matched to (exactly, or within ``tol``
    on ``vertices_3``); likewise for the other two sets. Features are detected once per
    image, so a feature matched in two pairs lands on the same vertex of the shared scan.

    Parameters
    ----------
    matches_12, matches_23, matches_13 : FeatureMatches or pair of (p,) int64 vertex arrays
        Matches of scan 1 with 2, 2 with 3 and 1 with 3 (in that direction).
    vertices_3 : (n3, 3) float64, optional
        Scan 3's vertices, for a tolerant closure.
    tol : float
        Closure tolerance (mm) on ``vertices_3``: SIFT keypoints a pixel apart may land
        on neighbouring vertices.

    Returns
    -------
    CycleCheck
        ``keep_12, keep_23, keep_13`` masks over the three sets.
    """
    return cycle_consistent(_pair(matches_12), _pair(matches_23), _pair(matches_13),
                            vertices_3=vertices_3, tol=tol)


# --------------------------------------------------------------------------------------
# one pair, end to end
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class FeatureMatches:
    """Reliable texture feature matches between two scans.

    Attributes
    ----------
    pix_1, pix_2 : (p, 2) float64
        ``(x, y)`` pixel positions in each scan's own UV image (same layout).
    v_1, v_2 : (p,) int64
        The vertices under them.
    distance : (p,) float64
        Equation-9 distance ``||C_21 Phi_x - Phi_y||`` of each kept match.
    eps : float
        Threshold used (absolute).
    n_raw : int
        Mutual, ratio-test SIFT matches.
    n_on_mesh : int
        Of those, with both ends on covered pixels.
    n_kept : int
        After equation 9 (``== p``).
    """

    pix_1: np.ndarray
    pix_2: np.ndarray
    v_1: np.ndarray
    v_2: np.ndarray
    distance: np.ndarray
    eps: float
    n_raw: int
    n_on_mesh: int
    n_kept: int

    def __len__(self) -> int:
        return int(self.v_1.shape[0])

    def select(self, keep: np.ndarray) -> "FeatureMatches":
        """The subset ``keep`` ((p,) bool or indices), e.g. after :func:`three_cycle_filter`;
        the counts before filtering are kept, ``n_kept`` becomes the new size."""
        k = np.asarray(keep)
        if k.dtype == bool and k.shape != (len(self),):
            raise InputError("keep", f"must have shape ({len(self)},), got {k.shape}")
        pix_1, pix_2, v_1, v_2, d = (a[k] for a in (self.pix_1, self.pix_2, self.v_1, self.v_2, self.distance))
        return FeatureMatches(pix_1=pix_1, pix_2=pix_2, v_1=v_1, v_2=v_2, distance=d, eps=self.eps,
                              n_raw=self.n_raw, n_on_mesh=self.n_on_mesh, n_kept=int(len(v_1)))


def _evecs_of(name, spec):
    """Spectrum (``.basis.evecs``), Eigenbasis (``.evecs``) or an (n, k) array."""
    if hasattr(spec, "basis"):
        spec = spec.basis
    if hasattr(spec, "evecs"):
        spec = spec.evecs
    e = np.asarray(spec, dtype=np.float64)
    if e.ndim != 2:
        raise InputError(name, f"needs (n, k) eigenvectors, got shape {e.shape}")
    return e


def reliable_matches(mesh_1: TexturedMesh, images_1: UVImages, spec_1, mesh_2: TexturedMesh,
                     images_2: UVImages, spec_2, C_21: np.ndarray, *, ratio: float = 0.8,
                     max_features: int = 4000, erode: int = 3, contrast_threshold: float = 0.02,
                     eps: float | None = None, eps_rel: float = 0.5) -> FeatureMatches:
    """SIFT matches between two scans' UV textures that the functional map accepts.

    Parameters
    ----------
    mesh_1, mesh_2 : TexturedMesh
    images_1, images_2 : UVImages
        Their UV images (:func:`~mmbuild.uv.scan.unwrap_scan`, with ``texture`` and
        ``raster``), best in one shared layout.
    spec_1, spec_2 : Spectrum, Eigenbasis or (n, k) array
        Laplace-Beltrami eigenvectors of each mesh.
    C_21 : (k2, k1) float64
        Functional map, functions on mesh 1 -> functions on mesh 2.
    ratio, max_features, erode, contrast_threshold
        SIFT matching, see :func:`sift_matches`.
    eps, eps_rel
        Equation-9 threshold, see :func:`filter_matches`.

    Returns
    -------
    FeatureMatches
    """
    for i, (mesh, im) in enumerate(((mesh_1, images_1), (mesh_2, images_2)), start=1):
        if im.texture is None:
            raise InputError(f"images_{i}", "has no texture to detect features in")
        if im.raster is None:
            raise InputError(f"images_{i}", "has no rasterisation (raster is None)")
    e1, e2 = _evecs_of("spec_1", spec_1), _evecs_of("spec_2", spec_2)
    for i, (mesh, e) in enumerate(((mesh_1, e1), (mesh_2, e2)), start=1):
        if e.shape[0] != mesh.n_vertices:
            raise InputError(f"spec_{i}", f"has {e.shape[0]} rows but mesh_{i} has {mesh.n_vertices} vertices")
    pix_1, pix_2 = sift_matches(images_1.texture, images_1.mask, images_2.texture, images_2.mask,
                                ratio=ratio, max_features=max_features, erode=erode,
                                contrast_threshold=contrast_threshold)
    v_1, ok_1 = pixels_to_vertices(images_1, pix_1, mesh_1.faces)
    v_2, ok_2 = pixels_to_vertices(images_2, pix_2, mesh_2.faces)
    on = ok_1 & ok_2
    test = fmap_distance_test(C_21, e1, e2, v_1[on], v_2[on], eps=eps, eps_rel=eps_rel)
    keep = np.flatnonzero(on)[test.keep]
    log.info("%s -> %s: %d SIFT matches, %d on both meshes, %d pass equation 9 (eps %.3g)",
             mesh_1.name, mesh_2.name, len(pix_1), int(on.sum()), keep.size, test.eps)
    return FeatureMatches(pix_1=pix_1[keep], pix_2=pix_2[keep], v_1=v_1[keep], v_2=v_2[keep],
                          distance=test.distance[test.keep], eps=test.eps, n_raw=int(len(pix_1)),
                          n_on_mesh=int(on.sum()), n_kept=int(keep.size))
