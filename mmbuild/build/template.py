"""The template a build resamples every scan onto: the region of the reference UV image the
aligned scans cover, or a user's template mesh moved onto the reference landmarks."""

from __future__ import annotations

import numpy as np

from mmbuild.errors import InputError, MmbuildError
from mmbuild.landmarks import JAW, LEFT_BROW, N_LANDMARKS, RIGHT_BROW
from mmbuild.uv.layout import UVLayout
from mmbuild.uv.placement import place
from mmbuild.uv.resample import Template

__all__ = ["face_region", "template_from_mesh", "jaw_distance"]


def template_from_mesh(path, layout: UVLayout, ref_lm: np.ndarray, size) -> Template:
    """A user-given template mesh as a :class:`Template` in the reference UV image.

    Parameters
    ----------
    path : path-like
        Mesh file with landmarks (the sidecar convention of :func:`mmbuild.io.find_landmarks`).
    layout : UVLayout
    ref_lm : (L, 2) float64
        Reference landmark pixels.
    size : (int, int)

    Returns
    -------
    Template
        Landmark indices are the template vertices nearest to its landmarks.
    """
    from scipy.spatial import cKDTree

    from mmbuild.align.tps import fit_tps
    from mmbuild.io import load_mesh

    mesh = load_mesh(path)
    if mesh.landmarks is None or mesh.landmarks.shape[0] != ref_lm.shape[0]:
        has = "none" if mesh.landmarks is None else mesh.landmarks.shape[0]
        raise InputError(path, f"a template needs {ref_lm.shape[0]} landmarks (a sidecar landmark file), it has {has}")
    pl = place(mesh, projection=layout.projection)
    to_px = lambda x: layout.uv_to_pixel(layout.to_uv(layout.project(pl.apply(x))), size)  # noqa: E731
    warp = fit_tps(to_px(mesh.landmarks), ref_lm)
    pixels = warp(to_px(mesh.vertices))
    _, lm_idx = cKDTree(mesh.vertices).query(mesh.landmarks)
    return Template(pixels=pixels, faces=mesh.faces, landmark_indices=np.asarray(lm_idx, np.int64),
                    size=tuple(size))


def face_region(covered: np.ndarray, ref_lm: np.ndarray, crop: str = "face", *,
                facing: np.ndarray | None = None, jaw_mm: np.ndarray | None = None,
                below_jaw: float = np.inf) -> np.ndarray:
    """The template region: reference pixels covered by enough scans, cropped by ``crop``
    (see ``TemplateOptions.region``; ``facing``: pixels whose surface faces the
    cylinder's side), the largest connected piece with its holes filled where covered.

    With ``crop="all"`` and a ``jaw_mm`` image ``(H, W)`` (each pixel's 3D distance
    from the nearest jaw landmark), pixels below the jaw line farther than ``below_jaw``
    from it are left out.
    """
    from scipy import ndimage
    from scipy.spatial import ConvexHull
    from skimage.draw import polygon

    h, w = covered.shape
    lm = np.asarray(ref_lm, dtype=np.float64)
    height = lm[:, 1].max() - lm[:, 1].min()
    brows = lm[[*RIGHT_BROW, *LEFT_BROW]] if lm.shape[0] == N_LANDMARKS else lm[lm[:, 1] < np.percentile(lm[:, 1], 20)]
    forehead = brows - [0.0, 0.45 * height]
    pts = np.concatenate([lm, forehead])
    c = pts.mean(0)
    pts = c + 1.06 * (pts - c)
    hull = ConvexHull(pts)
    rr, cc = polygon(pts[hull.vertices, 1], pts[hull.vertices, 0], (h, w))
    inside = np.zeros((h, w), bool)
    inside[rr, cc] = True
    region = covered & inside
    if crop != "face":
        # beyond the landmark hull: only surface facing the cylinder's side more than its
        # axis (a UV pixel end-on spans millimetres and nothing anchors the map there)
        region = covered & (inside | (True if facing is None else facing))
    if crop == "shared" or (crop == "all" and jaw_mm is not None):
        jaw = _jaw_points(lm)
        jaw = jaw[np.argsort(jaw[:, 0])]
        jaw_row = np.interp(np.arange(w), jaw[:, 0], jaw[:, 1])
        if crop == "shared":
            # not under the chin: below the jaw line the landmark TPS only extrapolates
            # (there the spread measured 3-7 mm on ICT-FaceKit scans)
            region &= np.arange(h)[:, None] <= (jaw_row + 0.04 * height)[None, :]
        else:
            # under the chin only so far from the jaw: the spread grows with that distance
            jd = np.asarray(jaw_mm, dtype=np.float64)
            if jd.shape != (h, w):
                raise ValueError(f"jaw_mm must have shape {(h, w)}, got {jd.shape}")
            region &= ~((np.arange(h)[:, None] > jaw_row[None, :]) & (jd > below_jaw))
    lab, k = ndimage.label(region)
    if k == 0:
        raise MmbuildError("no reference pixel is covered by enough scans to form a template "
                           "(lower template.coverage)")
    sizes = np.bincount(lab.ravel())[1:]
    region = lab == (np.argmax(sizes) + 1)
    return ndimage.binary_fill_holes(region) & covered


def jaw_distance(mean_xyz: np.ndarray, valid: np.ndarray, ref_lm: np.ndarray) -> np.ndarray:
    """Per reference pixel, the 3D distance (scan units) of the group's mean surface point
    from the nearest jaw landmark ``(H, W)`` (``inf`` where no scan covers it)."""
    from scipy.spatial import cKDTree

    from mmbuild.uv.resample import bilinear

    jaw, ok = bilinear(mean_xyz.astype(np.float32), _jaw_points(np.asarray(ref_lm, dtype=np.float64)), mask=valid)
    out = np.full(valid.shape, np.inf)
    if ok.any():
        out[valid] = cKDTree(jaw[ok]).query(mean_xyz[valid])[0]
    return out


def _jaw_points(lm: np.ndarray) -> np.ndarray:
    """The jaw contour's landmark pixels ``(k, 2)``: iBUG 0-16, or with another landmark set
    the lowest fifth (the largest rows)."""
    return lm[list(JAW)] if lm.shape[0] == N_LANDMARKS else lm[lm[:, 1] > np.percentile(lm[:, 1], 80)]
