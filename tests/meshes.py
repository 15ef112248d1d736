"""Analytic test meshes (closed-form surfaces, so expected UVs and positions are exact)."""

import numpy as np


def _ring_faces(n_rows, n_cols, *, closed=True):
    """Triangles of a grid of ``n_rows`` rings of ``n_cols`` vertices around the y axis
    (row-major, rows bottom to top; ``closed``: the last column joins the first), facing
    outwards."""
    idx = np.arange(n_rows * n_cols).reshape(n_rows, n_cols)
    faces = []
    for j in range(n_cols if closed else n_cols - 1):
        j1 = (j + 1) % n_cols
        a, b = idx[:-1, j], idx[:-1, j1]
        c, d = idx[1:, j], idx[1:, j1]
        # counter-clockwise seen from outside: the angle grows to the right, up the rows
        faces.append(np.stack([a, b, d], 1))
        faces.append(np.stack([a, d, c], 1))
    return np.concatenate(faces).astype(np.int64)


def cylinder(radius=50.0, height=120.0, n_theta=96, n_y=40, *, closed=True, theta_range=None):
    """A cylinder around the y axis, vertices at (r sin θ, y, r cos θ), faces facing outwards.

    Returns vertices (n, 3), faces (m, 3), theta (n,), y (n,).
    """
    if theta_range is None:
        th = -np.pi + 2 * np.pi * (np.arange(n_theta) + 0.5) / n_theta
    else:
        th = np.linspace(theta_range[0], theta_range[1], n_theta)
        closed = False
    ys = np.linspace(-height / 2, height / 2, n_y)
    T, Y = np.meshgrid(th, ys)  # (n_y, n_theta)
    v = np.stack([radius * np.sin(T), Y, radius * np.cos(T)], axis=-1).reshape(-1, 3)
    return v, _ring_faces(n_y, n_theta, closed=closed), T.ravel(), Y.ravel()


def capsule(radius=50.0, height=60.0, n_theta=96, n_s=60):
    """A capsule around the y axis: a cylinder ``0 <= y <= height`` on a hemisphere of the same
    radius centred at the origin (the bottom pole ring left out), faces facing outwards.

    Returns vertices (n, 3), faces (m, 3), theta (n,) and the capsule height coordinate
    ``h`` (n,) of :func:`mmbuild.uv.layout.project` with pivot ``(0, radius)``: ``y`` on the
    cylinder, ``-radius * φ`` on the hemisphere (``φ`` the angle below the equator).
    """
    th = -np.pi + 2 * np.pi * (np.arange(n_theta) + 0.5) / n_theta
    hs = np.linspace(-0.45 * np.pi * radius, height, n_s)
    T, H = np.meshgrid(th, hs)
    phi = np.clip(-H / radius, 0.0, None)
    rho = np.where(H >= 0, radius, radius * np.cos(phi))
    Y = np.where(H >= 0, H, -radius * np.sin(phi))
    v = np.stack([rho * np.sin(T), Y, rho * np.cos(T)], axis=-1).reshape(-1, 3)
    return v, _ring_faces(n_s, n_theta), T.ravel(), H.ravel()


def uv_sphere(radius=50.0, n_phi=96, n_el=48):
    """A latitude/longitude sphere without pole vertices (rings from -80° to 80°)."""
    ph = -np.pi + 2 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    el = np.linspace(-np.radians(80), np.radians(80), n_el)
    P, E = np.meshgrid(ph, el)
    v = np.stack([radius * np.cos(E) * np.sin(P), radius * np.sin(E), radius * np.cos(E) * np.cos(P)],
                 axis=-1).reshape(-1, 3)
    return v, _ring_faces(n_el, n_phi), P.ravel(), E.ravel()


def grid_faces(nx, ny):
    """Triangles of an ny x nx vertex grid (row-major), counter-clockwise in (x, y)."""
    faces = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a, b, c, d = j * nx + i, j * nx + i + 1, (j + 1) * nx + i, (j + 1) * nx + i + 1
            faces += [[a, b, d], [a, d, c]]
    return np.array(faces, dtype=np.int64)
