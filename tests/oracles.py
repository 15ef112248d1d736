"""Test oracles: slow, obviously-correct reference implementations the tests compare with."""

import numpy as np

from mmbuild.uv.layout import UVTriangles, triangles_in_unit_square
from mmbuild.uv.rasterise import Rasterisation, _check_soup, _depth01


def rasterise_reference(soup: UVTriangles, size) -> Rasterisation:
    """Pure numpy rasteriser (slow; for tests and tiny meshes): same contract as
    :meth:`UVRasteriser.rasterise`. Pixel centres on a shared edge go to either face."""
    _check_soup(soup)
    h, w = (size, size) if np.isscalar(size) else tuple(int(s) for s in size)
    face_id = np.full((h, w), -1, dtype=np.int64)
    bary = np.zeros((h, w, 3), dtype=np.float32)
    best = np.full((h, w), np.inf)
    d01 = _depth01(soup.depth)
    px = soup.corners.copy()
    px[:, :, 0] = px[:, :, 0] * w - 0.5
    px[:, :, 1] = (1.0 - px[:, :, 1]) * h - 0.5
    for t in np.flatnonzero(triangles_in_unit_square(soup.corners)):
        p = px[t]
        x0 = max(int(np.floor(p[:, 0].min())), 0)
        x1 = min(int(np.ceil(p[:, 0].max())), w - 1)
        y0 = max(int(np.floor(p[:, 1].min())), 0)
        y1 = min(int(np.ceil(p[:, 1].max())), h - 1)
        if x1 < x0 or y1 < y0:
            continue
        X, Y = np.meshgrid(np.arange(x0, x1 + 1, dtype=np.float64), np.arange(y0, y1 + 1, dtype=np.float64))
        T = np.array([[p[0, 0] - p[2, 0], p[1, 0] - p[2, 0]], [p[0, 1] - p[2, 1], p[1, 1] - p[2, 1]]])
        det = np.linalg.det(T)
        if abs(det) < 1e-14:
            continue
        Ti = np.linalg.inv(T)
        dx, dy = X - p[2, 0], Y - p[2, 1]
        b0 = Ti[0, 0] * dx + Ti[0, 1] * dy
        b1 = Ti[1, 0] * dx + Ti[1, 1] * dy
        b2 = 1.0 - b0 - b1
        eps = -1e-9
        inside = (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
        z = b0 * d01[t, 0] + b1 * d01[t, 1] + b2 * d01[t, 2]
        sub_best = best[y0:y1 + 1, x0:x1 + 1]
        win = inside & (z < sub_best)
        if not win.any():
            continue
        sub_best[win] = z[win]
        face_id[y0:y1 + 1, x0:x1 + 1][win] = soup.face_ids[t]
        bary[y0:y1 + 1, x0:x1 + 1][win] = np.stack([b0, b1, b2], axis=-1)[win]
    return Rasterisation(face_id=face_id, bary=bary)
