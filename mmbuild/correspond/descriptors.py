"""Face-specific candidate functions for functional maps ("Functional Faces", section 4).

Every function here is a scalar (or a stack of scalars) per mesh vertex, meant to be
approximately preserved between faces: curvature and shape index, geodesic distance
to boundaries (mouth, eyes, the outer rim), heat- and wave-kernel signatures, texture
channels, their ICA decomposition into melanin / haemoglobin (Tsumura et al. 2003), the
ICA reconstruction error as a non-skin score, eye-white and texture-edge masks turned
into geodesic distance maps, and geodesic distance to landmarks.
:func:`candidate_functions` assembles them into the matrix ``F (n, p)`` that
:mod:`mmbuild.correspond.fmaps` consumes.

Conventions
-----------
* Curvature signs assume outward normals (counter-clockwise faces seen from outside):
  a sphere of radius ``R`` has mean curvature ``H = +1/R`` and Gaussian curvature
  ``K = 1/R^2``; principal curvatures ``k1 >= k2``.
* Shape index ``S = (2/pi) arctan((k1 + k2) / (k1 - k2))`` in ``[-1, 1]``:
  ``+1`` convex cap (nose tip, a sphere seen from outside), ``+0.5`` ridge (cylinder),
  ``0`` saddle, ``-0.5`` rut, ``-1`` cup.  (Koenderink's original has the opposite
  sign; ours makes convex features positive, like ``H``.)  Planar points (``k1 = k2 = 0``)
  get ``0``.
* Geodesic distances are in mesh units (mm); vertices not connected to any source get
  ``inf``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mmbuild.errors import InputError
from mmbuild.geometry.curvature import curvatures, log_abs
from mmbuild.geometry.geodesics import HeatGeodesics, boundary_distance, landmark_distances
from mmbuild.geometry.laplacian import Eigenbasis, as_vertices_faces
from mmbuild.geometry.topology import nearest_vertices
from mmbuild.mesh import TexturedMesh

__all__ = ['hks_times', 'hks', 'wks', 'vertex_texture', 'corner_pixel_coords', 'TextureICA', 'texture_ica',
           'non_skin_mask', 'eye_white_mask', 'texture_edge_vertices', 'texture_edges_distance',
           'normalise_columns', 'candidate_functions']

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- spectral signatures

def _nonzero_evals(evals: np.ndarray) -> np.ndarray:
    lam = np.maximum(np.asarray(evals, dtype=np.float64), 0.0)
    if lam.size < 2 or lam[-1] <= 0:
        raise InputError("basis", "needs at least one non-zero eigenvalue")
    return lam > 1e-8 * lam[-1]


def hks_times(evals: np.ndarray, n_times: int = 30) -> np.ndarray:
    """Standard HKS times (Sun, Ovsjanikov & Guibas 2009).

    Log-spaced from ``4 ln 10 / lambda_max`` to ``4 ln 10 / lambda_1`` (``lambda_1`` the
    first non-zero eigenvalue): the range over which the truncated spectrum resolves
    the heat kernel.

    Parameters
    ----------
    evals : (k,) float64
    n_times : int

    Returns
    -------
    (n_times,) float64
    """
    lam = np.maximum(np.asarray(evals, dtype=np.float64), 0.0)
    nz = _nonzero_evals(lam)
    lo, hi = 4 * np.log(10) / lam[-1], 4 * np.log(10) / lam[nz][0]
    return np.geomspace(lo, hi, int(n_times))


def hks(basis: Eigenbasis, *, n_times: int = 30, times=None, scaled: bool = True) -> np.ndarray:
    """Heat kernel signature ``sum_i exp(-lambda_i t) phi_i(x)^2``.

    Parameters
    ----------
    basis : Eigenbasis
    n_times : int
        Number of standard times (:func:`hks_times`), ignored when ``times`` is given.
    times : (T,) float64, optional
    scaled : bool
        Divide each time by the heat trace ``sum_i exp(-lambda_i t)`` (the
        M-weighted integral of the HKS), so every column integrates to ``1`` over the
        surface: independent of mesh density and comparable across meshes.

    Returns
    -------
    (n, T) float64
    """
    lam = np.maximum(basis.evals, 0.0)
    t = hks_times(lam, n_times) if times is None else np.asarray(times, dtype=np.float64).ravel()
    E = np.exp(-np.outer(lam, t))              # (k, T)
    out = (basis.evecs ** 2) @ E
    if scaled:
        out /= E.sum(axis=0)[None, :]
    return out


def wks(basis: Eigenbasis, *, n_energies: int = 100, sigma_factor: float = 7.0, energies=None,
        sigma: float | None = None) -> np.ndarray:
    """Wave kernel signature (Aubry, Schlickewei & Cremers 2011).

    ``WKS(x, e) = sum_i phi_i(x)^2 g_i(e) / sum_i g_i(e)``, ``g_i(e) =
    exp(-(e - log lambda_i)^2 / (2 sigma^2))`` over the non-zero eigenvalues.  Default
    energies: ``n_energies`` values evenly spaced in ``[log lambda_1 + 2 sigma,
    log lambda_max - 2 sigma]`` with ``sigma = sigma_factor * (log lambda_max -
    log lambda_1) / n_energies``.  The normalisation by ``sum_i g_i(e)`` makes every
    column integrate to ``1``.

    Parameters
    ----------
    basis : Eigenbasis
    n_energies : int
    sigma_factor : float
    energies : (E,) float64, optional
        Log-eigenvalue centres (overrides the default).
    sigma : float, optional
        Band width in log-eigenvalue (overrides ``sigma_factor``).

    Returns
    -------
    (n, E) float64
    """
    lam = np.maximum(basis.evals, 0.0)
    nz = _nonzero_evals(lam)
    loglam = np.log(lam[nz])
    phi2 = basis.evecs[:, nz] ** 2
    e_min, e_max = loglam[0], loglam[-1]
    if sigma is None:
        sigma = sigma_factor * (e_max - e_min) / max(int(n_energies), 1)
    if energies is None:
        energies = np.linspace(e_min + 2 * sigma, e_max - 2 * sigma, int(n_energies)) \
            if e_max - e_min > 4 * sigma else np.linspace(e_min, e_max, int(n_energies))
    e = np.asarray(energies, dtype=np.float64).ravel()
    if not sigma > 0:
        raise InputError("sigma", f"must be positive, got {sigma}")
    G = np.exp(-((e[None, :] - loglam[:, None]) ** 2) / (2 * sigma * sigma))  # (k', E)
    norm = G.sum(axis=0)
    return (phi2 @ G) / np.where(norm > 0, norm, 1.0)[None, :]


# --------------------------------------------------------------------------- texture

def corner_pixel_coords(mesh: TexturedMesh) -> np.ndarray:
    """Pixel coordinates of every face corner in the mesh's texture image.

    ``x = u W - 0.5`` (column), ``y = (1 - v) H - 0.5`` (row): pixel centres at integers,
    row 0 at the top, texture coordinates with origin bottom-left (the house convention).

    Parameters
    ----------
    mesh : TexturedMesh
        With ``uv``, ``faces_uv`` and ``texture``.

    Returns
    -------
    (m, 3, 2) float64
        ``[f, c] = (x, y)`` of corner ``c`` of face ``f``.
    """
    if not mesh.has_texture:
        raise InputError(mesh.source, "has no texture image with uv / faces_uv")
    H, W = mesh.texture.shape[:2]
    uv = np.asarray(mesh.uv, dtype=np.float64)[np.asarray(mesh.faces_uv)]
    return np.stack([uv[..., 0] * W - 0.5, (1.0 - uv[..., 1]) * H - 0.5], axis=-1)


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img (H, W, C)`` at pixel coordinates (clamped to the border)."""
    H, W = img.shape[:2]
    x = np.clip(x, 0.0, W - 1.0)
    y = np.clip(y, 0.0, H - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), W - 2) if W > 1 else np.zeros(x.shape, np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2) if H > 1 else np.zeros(y.shape, np.int64)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    im = img.astype(np.float64, copy=False)
    return ((im[y0, x0] * (1 - fx) + im[y0, x1] * fx) * (1 - fy)
            + (im[y1, x0] * (1 - fx) + im[y1, x1] * fx) * fy)


def vertex_texture(mesh: TexturedMesh) -> np.ndarray:
    """Per-vertex RGB colour.

    With a texture image: bilinear samples at every face corner's texture coordinate,
    averaged over the corners of each vertex (so vertices on an atlas seam get the
    mean of their charts' colours).  Coordinates outside ``[0, 1]`` clamp to the image
    border.  Grey textures are replicated to three channels and alpha is dropped.
    Otherwise ``mesh.vertex_colors``.

    Parameters
    ----------
    mesh : TexturedMesh

    Returns
    -------
    (n, 3) float64
        In ``[0, 1]``; vertices no face references get the mean colour.
    """
    n = mesh.n_vertices
    if mesh.has_texture:
        tex = np.asarray(mesh.texture)
        if tex.ndim == 2:
            tex = tex[:, :, None]
        tex = tex[:, :, :3]
        if tex.shape[2] == 1:
            tex = np.repeat(tex, 3, axis=2)
        elif tex.shape[2] == 2:
            tex = np.repeat(tex[:, :, :1], 3, axis=2)
        xy = corner_pixel_coords(mesh).reshape(-1, 2)
        col = _bilinear(tex, xy[:, 0], xy[:, 1])
        vid = np.asarray(mesh.faces, dtype=np.int64).ravel()
        cnt = np.bincount(vid, minlength=n).astype(np.float64)
        rgb = np.stack([np.bincount(vid, col[:, c], minlength=n) for c in range(3)], axis=1)
        have = cnt > 0
        rgb[have] /= cnt[have, None]
        rgb[~have] = rgb[have].mean(axis=0) if have.any() else 0.0
        return rgb
    if mesh.vertex_colors is not None:
        vc = np.asarray(mesh.vertex_colors, dtype=np.float64)
        if vc.shape != (n, 3):
            raise InputError(mesh.source, f"vertex_colors must have shape ({n}, 3), got {vc.shape}")
        return vc.copy()
    raise InputError(mesh.source, "has neither a texture (uv, faces_uv, texture) nor vertex colours")


@dataclass(frozen=True, eq=False)
class TextureICA:
    """ICA of skin colour in optical density (Tsumura et al. 2003).

    Attributes
    ----------
    channels : (n, c) float64
        Independent components, unit variance.  For ``c = 2`` the channel whose density
        vector has the smaller green-minus-blue share comes first (melanin-like: its
        absorption rises towards blue) and the other second (haemoglobin-like: green
        absorption peak).  This is a heuristic: on textures with baked-in shading one
        channel is often the grey shading direction instead (seen on the menpo3d
        "james" photo texture), so treat the names as hints.  Signs make each density
        vector sum positive (larger value = more pigment).
    mixing : (3, c) float64
        Density vector of each channel (optical density per unit of the channel).
    mean : (3,) float64
        Mean optical density.
    error : (n,) float64
        Relative reconstruction error ``|rgb - rgb_hat| / |rgb|`` from the ``c``
        channels: large where colour is not explained by the two skin chromophores
        (eyebrows, eyes, hair), the non-skin score of the paper.
    """

    channels: np.ndarray
    mixing: np.ndarray
    mean: np.ndarray
    error: np.ndarray


def _check_rgb(rgb, name="rgb") -> np.ndarray:
    c = np.asarray(rgb, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise InputError(name, f"must have shape (n, 3), got {c.shape}")
    if not np.isfinite(c).all():
        raise InputError(name, "contains NaN/inf")
    return c


def texture_ica(rgb: np.ndarray, *, n_components: int = 2, seed: int = 0, eps: float = 1.0 / 255.0,
                mask: np.ndarray | None = None, max_samples: int = 50_000) -> TextureICA:
    """FastICA on optical density ``-log(rgb)``: melanin and haemoglobin channels.

    Skin colour in optical density is close to a mean plus non-negative amounts of two
    chromophore density vectors (Tsumura et al. 2003); FastICA recovers them up to order
    and scale.  (Tsumura additionally removes shading, which adds along the grey
    direction; scans with diffuse albedo do not need it.)

    Parameters
    ----------
    rgb : (n, 3) float64 in [0, 1]
    n_components : int
        1 or 2 (a third would reconstruct every colour exactly).
    seed : int
        FastICA random state (the result is deterministic for a given seed).
    eps : float
        Colours are clipped to ``[eps, 1]`` before the logarithm.
    mask : (n,) bool, optional
        Vertices used to fit the ICA (e.g. skin); all vertices are transformed.
    max_samples : int
        Fit on at most this many (evenly strided) samples.

    Returns
    -------
    TextureICA
    """
    from sklearn.decomposition import FastICA

    c = _check_rgb(rgb)
    if n_components not in (1, 2):
        raise InputError("n_components", f"must be 1 or 2, got {n_components}")
    od = -np.log(np.clip(c, eps, 1.0))
    fit = od if mask is None else od[np.asarray(mask, dtype=bool)]
    if fit.shape[0] < 10:
        raise InputError("rgb", f"needs at least 10 samples to fit the ICA, got {fit.shape[0]}")
    if fit.shape[0] > max_samples:
        fit = fit[:: int(np.ceil(fit.shape[0] / max_samples))]
    ica = FastICA(n_components=n_components, whiten="unit-variance", random_state=seed, max_iter=500,
                  tol=1e-5)
    ica.fit(fit)
    mean = ica.mean_.copy()
    A = ica.mixing_.copy()              # (3, c)
    S = (od - mean) @ ica.components_.T  # (n, c)
    sgn = np.sign(A.sum(axis=0))
    sgn[sgn == 0] = 1.0
    A *= sgn
    S *= sgn
    if n_components == 2:
        share = (A[1] - A[2]) / np.maximum(np.abs(A).sum(axis=0), 1e-30)  # green minus blue
        order = np.argsort(share)  # melanin-like (blue-heavy) first
        A, S = A[:, order], S[:, order]
    od_hat = S @ A.T + mean
    rgb_hat = np.exp(-od_hat)
    err = np.linalg.norm(c - rgb_hat, axis=1) / np.maximum(np.linalg.norm(c, axis=1), eps)
    return TextureICA(channels=S, mixing=A, mean=mean, error=err)


def non_skin_mask(error: np.ndarray, *, threshold: float | None = None, n_mad: float = 3.0,
                  min_threshold: float = 0.01) -> np.ndarray:
    """Threshold the ICA reconstruction error: ``True`` = not skin (brows, eyes, hair).

    Parameters
    ----------
    error : (n,) float64
        :attr:`TextureICA.error`.
    threshold : float, optional
        Default: ``max(median + n_mad * 1.4826 * MAD, min_threshold)`` (a robust
        "3 sigma" above typical skin, but never below a 1 % colour error, so an almost
        perfectly explained texture does not flag its rounding noise).
    n_mad : float
    min_threshold : float

    Returns
    -------
    (n,) bool
    """
    e = np.asarray(error, dtype=np.float64)
    if e.ndim != 1:
        raise InputError("error", f"must have shape (n,), got {e.shape}")
    if threshold is None:
        med = float(np.median(e))
        mad = float(np.median(np.abs(e - med)))
        threshold = max(med + n_mad * 1.4826 * mad, min_threshold)
    return e > threshold


def eye_white_mask(rgb: np.ndarray, *, max_saturation: float = 0.2, min_value: float = 0.55) -> np.ndarray:
    """Low-saturation, bright vertices: the whites of the eyes (paper fig. 1 (t)).

    HSV saturation ``(max - min) / max`` and value ``max`` of the RGB channels.

    Parameters
    ----------
    rgb : (n, 3) float64 in [0, 1]
    max_saturation, min_value : float
        Thresholds (heuristic defaults for albedo textures; tune per data set).

    Returns
    -------
    (n,) bool
    """
    c = _check_rgb(rgb)
    mx = c.max(axis=1)
    mn = c.min(axis=1)
    sat = np.divide(mx - mn, mx, out=np.zeros_like(mx), where=mx > 0)
    return (sat <= max_saturation) & (mx >= min_value)


def texture_edge_vertices(image: np.ndarray, pixel_xy: np.ndarray, vertex_ids: np.ndarray | None = None, *,
                          n_vertices: int | None = None, sigma: float = 2.0, low_threshold=None,
                          high_threshold=None, radius: float = 1.0) -> np.ndarray:
    """Vertices that lie on a Canny edge of a (UV texture) image.

    Parameters
    ----------
    image : (H, W) or (H, W, C) float
        Row 0 at the top; colour is converted to luminance (Rec. 601 weights).
    pixel_xy : (q, 2) float64
        Pixel coordinates ``(x = column, y = row)`` of sample points, e.g. every face
        corner (:func:`corner_pixel_coords` reshaped to ``(3 m, 2)``).
    vertex_ids : (q,) int64, optional
        Vertex of each sample point (default ``arange(q)``: one point per vertex).
    n_vertices : int, optional
        Length of the returned mask (default ``vertex_ids.max() + 1``).
    sigma, low_threshold, high_threshold : float
        ``skimage.feature.canny`` parameters.
    radius : float
        Edge pixels are dilated by this radius (pixels) before sampling, so vertices
        spaced further apart than an edge is thick still register it.

    Returns
    -------
    (n,) bool
    """
    import cv2
    from skimage.feature import canny

    img = np.asarray(image, dtype=np.float64)
    if img.ndim == 3:
        if img.shape[2] >= 3:
            img = img[:, :, :3] @ np.array([0.299, 0.587, 0.114])
        else:
            img = img[:, :, 0]
    if img.ndim != 2:
        raise InputError("image", f"must have shape (H, W) or (H, W, C), got {np.shape(image)}")
    xy = np.asarray(pixel_xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise InputError("pixel_xy", f"must have shape (q, 2), got {xy.shape}")
    vid = np.arange(xy.shape[0]) if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64).ravel()
    if vid.shape[0] != xy.shape[0]:
        raise InputError("vertex_ids", f"must have one entry per pixel_xy row ({xy.shape[0]}), "
                                       f"got {vid.shape}")
    n = int(vid.max()) + 1 if n_vertices is None else int(n_vertices)
    edges = canny(img, sigma=sigma, low_threshold=low_threshold, high_threshold=high_threshold)
    r = int(np.ceil(radius))
    if r > 0:
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        edges = cv2.dilate(edges.astype(np.uint8), ker) > 0
    H, W = edges.shape
    xi = np.rint(xy[:, 0]).astype(np.int64)
    yi = np.rint(xy[:, 1]).astype(np.int64)
    inside = (xi >= 0) & (xi < W) & (yi >= 0) & (yi < H) & np.isfinite(xy).all(axis=1)
    hit = np.zeros(xy.shape[0], dtype=bool)
    hit[inside] = edges[yi[inside], xi[inside]]
    out = np.zeros(n, dtype=bool)
    out[vid[hit]] = True
    return out


def texture_edges_distance(heat: HeatGeodesics, image: np.ndarray, pixel_xy: np.ndarray,
                           vertex_ids: np.ndarray | None = None, *, sigma: float = 2.0,
                           low_threshold=None, high_threshold=None,
                           radius: float | None = None) -> np.ndarray:
    """Geodesic distance to the nearest texture-edge vertex (paper fig. 1 (a), (o)).

    Parameters
    ----------
    heat : HeatGeodesics
    image : (H, W) or (H, W, C) float
        The texture image (row 0 at the top).
    pixel_xy : (q, 2) float64
        Pixel coordinates of the sample points (see :func:`texture_edge_vertices`).
    vertex_ids : (q,) int64, optional
        Vertex of each sample point (default: one per vertex).
    sigma, low_threshold, high_threshold : float
        Canny parameters.
    radius : float, optional
        Edge dilation in pixels; default half the median mesh-edge length in pixels
        (measured over the mesh edges whose endpoints are both sampled, ignoring atlas
        seams), at least 1.

    Returns
    -------
    (n,) float64

    Raises
    ------
    InputError
        When no vertex lies on an edge.
    """
    n = heat.n_vertices
    xy = np.asarray(pixel_xy, dtype=np.float64)
    vid = np.arange(xy.shape[0]) if vertex_ids is None else np.asarray(vertex_ids, dtype=np.int64).ravel()
    if radius is None:
        radius = 1.0
        if vid.shape[0] == 3 * heat.faces.shape[0] and vertex_ids is not None:
            c = xy.reshape(-1, 3, 2)
            d = np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2).ravel()
        elif vid.shape[0] == n:
            f = heat.faces
            d = np.linalg.norm(xy[f] - xy[np.roll(f, -1, axis=1)], axis=2).ravel()
        else:
            d = np.array([])
        d = d[np.isfinite(d)]
        if d.size:
            med = float(np.median(d))
            radius = max(1.0, 0.5 * float(np.median(d[d <= 10 * med])))
    mask = texture_edge_vertices(image, xy, vid, n_vertices=n, sigma=sigma, low_threshold=low_threshold,
                                 high_threshold=high_threshold, radius=radius)
    if not mask.any():
        raise InputError("image", "no texture edge falls on any vertex")
    return heat.distance(mask)


# --------------------------------------------------------------------------- assembly

def normalise_columns(F: np.ndarray, mass) -> np.ndarray:
    """Zero M-weighted mean and unit M-norm per column.

    Parameters
    ----------
    F : (n, p) float64
    mass : (n, n) sparse matrix

    Returns
    -------
    (n, p) float64
        Constant columns become zero.
    """
    F = np.asarray(F, dtype=np.float64)
    one = np.ones(F.shape[0])
    m1 = mass @ one
    mean = (m1 @ F) / m1.sum()
    G = F - mean[None, :]
    nrm = np.sqrt(np.einsum("ij,ij->j", G, mass @ G))
    scale = np.abs(F).max(axis=0) if F.size else np.zeros(F.shape[1])
    ok = nrm > 1e-12 * np.maximum(scale, 1e-300) * np.sqrt(m1.sum())
    G[:, ok] /= nrm[ok]
    G[:, ~ok] = 0.0
    return G


def _finite(x: np.ndarray) -> np.ndarray:
    x = np.array(x, dtype=np.float64)
    bad = ~np.isfinite(x)
    if bad.any():
        good = x[~bad]
        fill = float(good.max()) if good.size else 0.0
        x[bad] = fill
    return x


def _winsorise(x: np.ndarray, q: float) -> np.ndarray:
    if q <= 0:
        return x
    lo, hi = np.quantile(x, [q, 1 - q])
    return np.clip(x, lo, hi)


def candidate_functions(mesh: TexturedMesh, basis: Eigenbasis, *, landmarks=None, use_texture: bool = True,
                        heat: HeatGeodesics | None = None, n_hks: int = 30, n_wks: int = 100,
                        per_loop_boundaries: bool = False, texture_edges: bool = True,
                        winsorise: float = 0.005, seed: int = 0, normalise: bool = True):
    """All candidate functions of section 4 as the columns of one matrix.

    Columns (names in the returned list):

    * ``mean_curvature``, ``gaussian_curvature``, ``log_abs_mean_curvature``,
      ``log_abs_gaussian_curvature``, ``shape_index`` (paper fig. 1 (g)-(k));
      raw curvatures are winsorised at the ``winsorise`` / ``1 - winsorise``
      quantiles first (single spiky vertices would otherwise dominate the norm);
    * ``boundary_distance`` (n) when the mesh is open, plus ``boundary_distance_<i>``
      per loop (longest first) with ``per_loop_boundaries``;
    * ``hks_<i>`` (``n_hks`` columns, (m)) and ``wks_<i>`` (``n_wks``, (l));
    * with ``use_texture`` and a texture or vertex colours: ``red``, ``green``,
      ``blue`` ((p)-(r)), ``ica_0``, ``ica_1`` (melanin- and haemoglobin-like,
      (b), (c): see :class:`TextureICA` for the order),
      ``ica_error``, ``non_skin_distance`` ((s) as a distance), ``eye_white_distance``
      ((t)), and with a texture image and ``texture_edges`` ``texture_edge_distance``
      ((o)); masks that come out empty (or cover everything) are skipped;
    * ``landmark_<j>`` geodesic distance per landmark ((v)).

    Infinite distances (pieces without a source) are replaced by the largest finite
    value.  With ``normalise`` every column has zero M-weighted mean and unit M-norm
    (:func:`normalise_columns`); constant columns are dropped.

    Parameters
    ----------
    mesh : TexturedMesh
    basis : Eigenbasis
        Of ``mesh.vertices`` / ``mesh.faces`` (its mass matrix weights the normalisation).
    landmarks : (L,) int64 vertex ids, or (L, 3) float64 positions, optional
        Default: ``mesh.landmarks`` mapped to the nearest vertices, if present.
    use_texture : bool
    heat : HeatGeodesics, optional
        Reuse pre-factorised heat-method operators of this mesh.
    n_hks, n_wks : int
    per_loop_boundaries : bool
    texture_edges : bool
    winsorise : float
    seed : int
        FastICA seed.
    normalise : bool

    Returns
    -------
    names : list of str, length p
    F : (n, p) float64
    """
    v, f = as_vertices_faces(mesh.vertices, mesh.faces)
    n = v.shape[0]
    if basis.n_vertices != n:
        raise InputError("basis", f"has {basis.n_vertices} vertices but the mesh has {n}")
    if heat is None:
        heat = HeatGeodesics(v, f)
    elif heat.n_vertices != n:
        raise InputError("heat", f"has {heat.n_vertices} vertices but the mesh has {n}")
    names: list[str] = []
    cols: list[np.ndarray] = []

    def add(name, x):
        names.append(name)
        cols.append(_finite(x))

    cv = curvatures(v, f)
    add("mean_curvature", _winsorise(cv.mean, winsorise))
    add("gaussian_curvature", _winsorise(cv.gaussian, winsorise))
    add("log_abs_mean_curvature", log_abs(cv.mean))
    add("log_abs_gaussian_curvature", log_abs(cv.gaussian))
    add("shape_index", cv.shape_index)

    if heat.boundary_mask.any():
        add("boundary_distance", boundary_distance(heat))
        if per_loop_boundaries:
            per = boundary_distance(heat, per_loop=True)
            for i in range(per.shape[1]):
                add(f"boundary_distance_{i}", per[:, i])

    if n_hks > 0:
        H = hks(basis, n_times=n_hks)
        for i in range(H.shape[1]):
            add(f"hks_{i:02d}", H[:, i])
    if n_wks > 0:
        W = wks(basis, n_energies=n_wks)
        for i in range(W.shape[1]):
            add(f"wks_{i:03d}", W[:, i])

    if use_texture and (mesh.has_texture or mesh.vertex_colors is not None):
        rgb = vertex_texture(mesh)
        for c, nm in enumerate(("red", "green", "blue")):
            add(nm, rgb[:, c])
        try:
            ica = texture_ica(rgb, seed=seed)
        except Exception as exc:  # degenerate colours (e.g. a constant texture)
            log.warning("%s: texture ICA skipped (%s)", mesh.name, exc)
            ica = None
        if ica is not None:
            add("ica_0", ica.channels[:, 0])
            add("ica_1", ica.channels[:, 1])
            add("ica_error", ica.error)
            for nm, mask in (("non_skin_distance", non_skin_mask(ica.error)),
                             ("eye_white_distance", eye_white_mask(rgb))):
                mask = mask & heat.referenced
                if mask.any() and not mask[heat.referenced].all():
                    add(nm, heat.distance(mask))
                else:
                    log.info("%s: %s skipped (empty or full mask)", mesh.name, nm)
        if texture_edges and mesh.has_texture:
            xy = corner_pixel_coords(mesh).reshape(-1, 2)
            try:
                add("texture_edge_distance",
                    texture_edges_distance(heat, mesh.texture, xy, np.asarray(mesh.faces).ravel()))
            except InputError as exc:
                log.info("%s: texture_edge_distance skipped (%s)", mesh.name, exc)

    if landmarks is None and mesh.landmarks is not None:
        landmarks = mesh.landmarks
    if landmarks is not None:
        lm = np.asarray(landmarks)
        if lm.ndim == 2 and lm.shape[1] == 3 and np.issubdtype(lm.dtype, np.floating):
            ids = nearest_vertices(v, lm, faces=f)
        elif lm.ndim == 1 and np.issubdtype(lm.dtype, np.integer):
            ids = lm.astype(np.int64)
        else:
            raise InputError("landmarks", f"must be (L,) vertex ids or (L, 3) positions, "
                                          f"got {lm.dtype} {lm.shape}")
        D = landmark_distances(heat, ids)
        for j in range(D.shape[1]):
            add(f"landmark_{j:02d}", D[:, j])

    F = np.stack(cols, axis=1)
    if normalise:
        F = normalise_columns(F, basis.mass)
        keep = np.abs(F).max(axis=0) > 0
        if not keep.all():
            log.info("%s: dropped constant candidate functions %s", mesh.name,
                     [nm for nm, k in zip(names, keep) if not k])
        F = F[:, keep]
        names = [nm for nm, k in zip(names, keep) if k]
    return names, F
