"""Time mmbuild.correspond.fmaps at face-scan sizes, and compare it with pyFM (``pip install pyfmaps``).

Synthetic face-like height fields ``z = h(x, y)`` over an ellipse, each triangulated from
its own jittered point set, so the true correspondence is "same (x, y)" and point-map
errors are in millimetres in that plane (the face is 170 mm tall).  Three parts:

1. one pair at ``--vertices`` (default 50k): eigenbasis, pairwise map with and without
   the orientation term, point map, ZoomOut (vertex-subsampled), errors;
2. groupwise maps over ``--shapes`` (default 10) different faces (5k vertices each):
   unconstrained and orthonormal, time, mean point-map error over all ordered pairs;
3. pyFM against mmbuild on one pair of different, bilaterally symmetric faces at
   ``--pyfm-vertices`` (default 8k) with k = 30 and 100 WKS descriptors on both sides:
   end to end (each library's own spectrum, descriptors and solver) and with the same
   eigenbasis and descriptors given to both.  Skipped when pyFM is not installed.

Run from the repository root: ``python examples/bench_fmaps_vs_pyfm.py [--quick]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial import Delaunay

from mmbuild.correspond import fmaps as fm
from mmbuild.correspond.descriptors import hks, wks
from mmbuild.geometry.laplacian import eigenbasis

AX, AY = 70.0, 85.0


def _g(x, y, x0, y0, sx, sy):
    return np.exp(-0.5 * (((x - x0) / sx) ** 2 + ((y - y0) / sy) ** 2))


def face_height(x, y, *, nose=22.0, eye=9.0, lips=6.0, bump=0.0):
    z = -(x ** 2) / 180.0 - (y ** 2) / 320.0
    z = z + nose * _g(x, y, 0, -2, 7, 18) + 6 * _g(x, y, 0, -14, 9, 6)
    z = z - eye * (_g(x, y, -30, 22, 11, 9) + _g(x, y, 30, 22, 11, 9))
    z = z + 5 * (_g(x, y, -30, 38, 16, 5) + _g(x, y, 30, 38, 16, 5))
    z = z + lips * _g(x, y, 0, -33, 17, 6) + 8 * _g(x, y, 0, -62, 20, 10)
    z = z + 7 * (_g(x, y, -38, -5, 12, 12) + _g(x, y, 38, -5, 12, 12))
    return z + bump * _g(x, y, 32, -25, 10, 10)


def face_mesh(n_vertices, seed, **shape):
    """About ``n_vertices`` jittered hexagonal samples of the ellipse, Delaunay, CCW from +z."""
    spacing = np.sqrt(2 * np.pi * AX * AY / (np.sqrt(3) * n_vertices))   # hexagonal cell (sqrt 3 / 2) s^2
    rng = np.random.default_rng(seed)
    h = spacing * np.sqrt(3) / 2
    rows = []
    for r, y in enumerate(np.arange(-AY, AY + h, h)):
        xs = np.arange(-AX, AX + spacing, spacing) + (spacing / 2 if r % 2 else 0)
        rows.append(np.stack([xs, np.full_like(xs, y)], 1))
    pts = np.concatenate(rows)
    pts = pts + rng.uniform(-0.3, 0.3, pts.shape) * spacing
    pts = pts[(pts[:, 0] / AX) ** 2 + (pts[:, 1] / AY) ** 2 < (1 - 0.6 * spacing / AX) ** 2]
    nb = int(2 * np.pi * np.sqrt((AX ** 2 + AY ** 2) / 2) / spacing)
    t = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(nb) / nb
    xy = np.concatenate([np.stack([AX * np.cos(t), AY * np.sin(t)], 1), pts])
    tri = Delaunay(xy).simplices.astype(np.int64)
    a, b, c = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    cw = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) < 0
    tri[cw] = tri[cw][:, [0, 2, 1]]
    return np.column_stack([xy, face_height(xy[:, 0], xy[:, 1], **shape)]), tri


def error(p2p_21, v1, v2):
    d = np.linalg.norm(v1[p2p_21, :2] - v2[:, :2], axis=1)
    return d.mean(), np.percentile(d, 95)


def side(p2p_21, v1, v2):
    keep = np.abs(v2[:, 0]) > 5
    return float(np.mean(np.sign(v1[p2p_21, 0][keep]) == np.sign(v2[keep, 0])))


def timed(f, repeat=1):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = f()
        best = min(best, time.perf_counter() - t)
    return out, best


def table(title, header, rows):
    print(f"\n{title}")
    w = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    line = "  ".join(f"{h:<{n}}" for h, n in zip(header, w))
    print(line)
    print("-" * len(line))
    for r in rows:
        print("  ".join(f"{str(x):<{n}}" for x, n in zip(r, w)))


def part_pair(n):
    v1, f1 = face_mesh(n, 1)
    v2, f2 = face_mesh(n * 1.1, 2)
    (b1, b2), t_eig = timed(lambda: (eigenbasis(v1, f1, k=60), eigenbasis(v2, f2, k=60)))
    (D1, D2), t_desc = timed(lambda: (np.hstack([hks(b1), wks(b1)]), np.hstack([hks(b2), wks(b2)])))
    args = (b1.evals, b1.evecs, b1.mass, D1, b2.evals, b2.evecs, b2.mass, D2)
    C0, t_plain = timed(lambda: fm.pairwise_map(*args, w_orient=0.0), 3)
    C, t_orient = timed(lambda: fm.pairwise_map(*args, faces_1=f1, faces_2=f2), 3)
    pe, t_exact = timed(lambda: fm.p2p_from_fmap(C, b1.evecs, b2.evecs), 3)
    p, t_p2p = timed(lambda: fm.p2p_from_fmap(C, b1.evecs, b2.evecs, faces_1=f1, faces_2=f2), 3)
    z, t_zo = timed(lambda: fm.zoomout(C, b1.evecs, b2.evecs, b2.mass, n_samples=5000, faces_1=f1, faces_2=f2))
    p0 = fm.p2p_from_fmap(C0, b1.evecs, b2.evecs)
    py = _pyfm_pair_times(v1, f1, v2, f2)
    rows = [
        ("eigenbasis k=60, both meshes", f"{t_eig:.2f}", py.get("basis", "-"), ""),
        ("HKS(30) + WKS(100), both", f"{t_desc:.2f}", py.get("descr", "-"), ""),
        ("pairwise_map 30x30, no orientation", f"{t_plain:.3f}", py.get("fit", "-"),
         "mean %.2f / p95 %.2f mm, correct side %.3f" % (*error(p0, v1, v2), side(p0, v1, v2))),
        ("pairwise_map 30x30, orientation term", f"{t_orient:.3f}", py.get("fit_orient", "-"), ""),
        ("p2p_from_fmap (exact nearest neighbours)", f"{t_exact:.3f}", py.get("p2p", "-"),
         "mean %.2f / p95 %.2f mm, correct side %.3f" % (*error(pe, v1, v2), side(pe, v1, v2))),
        ("p2p_from_fmap (mesh-guided, faces given)", f"{t_p2p:.3f}", "-",
         "mean %.2f / p95 %.2f mm, %.2f %% identical to exact" % (*error(p, v1, v2), 100 * np.mean(p == pe))),
        ("zoomout 30 -> 60, 5000 samples", f"{t_zo:.2f}", "-",
         "mean %.2f / p95 %.2f mm" % error(z.p2p_21, v1, v2)),
    ]
    table(f"1. one pair, {len(v1)} / {len(v2)} vertices (best of 3 for the fast steps; pyFM: its own "
          f"basis, WKS descriptors and solver on the same meshes)",
          ("step", "mmbuild s", "pyFM s", "accuracy (mmbuild)"), rows)


def _pyfm_pair_times(v1, f1, v2, f2) -> dict:
    """pyFM's seconds for the steps of part 1 (same meshes, k = 60, 30 x 30 map); {} without pyFM."""
    try:
        from pyFM.functional import FunctionalMapping
        from pyFM.mesh import TriMesh
    except ImportError:
        return {}
    m1, m2 = TriMesh(v1, f1), TriMesh(v2, f2)
    _, t_basis = timed(lambda: (m1.process(k=60, intrinsic=False), m2.process(k=60, intrinsic=False)))
    model = FunctionalMapping(m1, m2)
    _, t_descr = timed(lambda: model.preprocess(n_descr=100, descr_type="WKS", k_process=60, k_descr=60))
    _, t_fit = timed(lambda: model.fit(K=(30, 30), w_orient=0.0))
    _, t_fit_o = timed(lambda: model.fit(K=(30, 30), w_orient=1.0))
    _, t_p2p = timed(lambda: model.get_p2p(), 3)
    return {"basis": f"{t_basis:.2f}", "descr": f"{t_descr:.2f}", "fit": f"{t_fit:.3f}",
            "fit_orient": f"{t_fit_o:.3f}", "p2p": f"{t_p2p:.3f}"}


def part_group(s, n):
    rng = np.random.default_rng(0)
    shapes = []
    for i in range(s):
        shape = dict(nose=22 * (1 + 0.2 * rng.standard_normal()), eye=9 * (1 + 0.2 * rng.standard_normal()),
                     lips=6 * (1 + 0.2 * rng.standard_normal()), bump=6.0)
        v, f = face_mesh(n * rng.uniform(0.8, 1.2), 10 + i, **shape)
        b = eigenbasis(v, f, k=60)
        lm = np.array([[-30, 22], [30, 22], [0, -14], [-18, -33], [18, -33], [0, -62], [-38, -5], [38, -5]])
        land = np.exp(-(np.linalg.norm(v[:, None, :2] - lm[None], axis=2) / 20.0) ** 2)
        F = np.hstack([hks(b), wks(b), land])
        shapes.append((v, b, fm.descriptor_coefficients(b.evecs, b.mass, F)))
    evals = [x[1].evals for x in shapes]
    coefs = [x[2] for x in shapes]
    rows = []
    for orth in (False, True):
        G, t = timed(lambda: fm.groupwise_maps(evals, coefs, k=30, orthonormal=orth))
        errs = [error(fm.p2p_from_fmap(G.C(j, i), shapes[i][1].evecs, shapes[j][1].evecs),
                      shapes[i][0], shapes[j][0])[0] for i in range(s) for j in range(s) if i != j]
        eye = np.eye(30)
        cyc = max(np.abs(G.C(i, j) @ G.C(j, k) @ G.C(k, i) - eye).max()
                  for i in range(s) for j in range(s) for k in range(s))
        rows.append(("orthonormal" if orth else "unconstrained", f"{t:.2f}", G.n_iter, f"{G.energy:.4g}",
                     f"{cyc:.1e}", f"{np.mean(errs):.2f} / {np.max(errs):.2f}"))
    table(f"2. groupwise maps, {s} different faces, {min(len(x[0]) for x in shapes)}-"
          f"{max(len(x[0]) for x in shapes)} vertices, HKS + WKS + 8 landmark functions",
          ("variant", "seconds", "iterations", "energy (eq. 8)", "max cycle error",
           "p2p mean error, mean / worst pair (mm)"), rows)


def part_pyfm(n):
    try:
        from pyFM.functional import FunctionalMapping
        from pyFM.mesh import TriMesh
        from pyFM.spectral import mesh_FM_to_p2p
    except ImportError:
        print("\n3. pyFM comparison skipped: pyFM is not installed (pip install pyfmaps)")
        return
    v1, f1 = face_mesh(n, 102, nose=20.6, eye=11.4, lips=4.2)
    v2, f2 = face_mesh(n * 1.15, 202, nose=26.5, eye=8.3, lips=7.4)
    rows = []

    def ours(b1, b2, D1, D2, orient):
        kw = dict(faces_1=f1, faces_2=f2) if orient else dict(w_orient=0.0)
        t = [time.perf_counter()]
        C = fm.pairwise_map(b1.evals, b1.evecs, b1.mass, D1, b2.evals, b2.evecs, b2.mass, D2, k=30, **kw)
        t.append(time.perf_counter())
        p = fm.p2p_from_fmap(C, b1.evecs, b2.evecs)
        t.append(time.perf_counter())
        z = fm.zoomout(C, b1.evecs, b2.evecs, b2.mass, k_final=60)
        t.append(time.perf_counter())
        return p, z.p2p_21, np.diff(t)

    def theirs(m1, m2, orient, D=None):
        model = FunctionalMapping(m1, m2)
        if D is None:
            model.preprocess(n_descr=100, descr_type="WKS", k_process=60)
        else:
            model.preprocess(descr_type=None, k_process=60)
            model.add_descriptors(*D)
        t = [time.perf_counter()]
        model.fit(K=(30, 30), w_orient=1.0 if orient else 0.0)
        t.append(time.perf_counter())
        p = model.get_p2p()
        t.append(time.perf_counter())
        FM = model.zoomout_refine(nit=30, step=1)
        z = mesh_FM_to_p2p(FM, model.mesh1, model.mesh2)
        t.append(time.perf_counter())
        return p, z, np.diff(t)

    def row(name, f):
        (p, z, parts), t = timed(f)
        rows.append((name, f"{t:.2f}", " / ".join(f"{x:.2f}" for x in parts),
                     "%.2f / %.2f" % error(p, v1, v2), "%.2f / %.2f" % error(z, v1, v2),
                     f"{side(z, v1, v2):.3f}"))

    # end to end: each library's own eigenbasis (k = 60), 100 WKS, 30 x 30 map, ZoomOut to 60
    for orient in (False, True):
        def run_ours(orient=orient):
            b1, b2 = eigenbasis(v1, f1, k=60), eigenbasis(v2, f2, k=60)
            return ours(b1, b2, wks(b1), wks(b2), orient)

        def run_theirs(orient=orient):
            return theirs(TriMesh(v1, f1), TriMesh(v2, f2), orient)

        tag = "orientation" if orient else "no orientation"
        row(f"mmbuild end to end, {tag}", run_ours)
        row(f"pyFM end to end, {tag}", run_theirs)
    # same eigenbasis and descriptors for both (only the map solver differs)
    b1, b2 = eigenbasis(v1, f1, k=60), eigenbasis(v2, f2, k=60)
    D1, D2 = wks(b1), wks(b2)
    for orient in (False, True):
        def run_theirs_same(orient=orient):
            m1, m2 = TriMesh(v1, f1), TriMesh(v2, f2)
            for m, b in ((m1, b1), (m2, b2)):
                m.stiffness, m.mass = b.stiffness, b.mass
                m.eigenvalues, m.eigenvectors = b.evals, b.evecs
            return theirs(m1, m2, orient, (D1, D2))

        tag = "orientation" if orient else "no orientation"
        row(f"mmbuild, same basis + WKS, {tag}", lambda orient=orient: ours(b1, b2, D1, D2, orient))
        row(f"pyFM, same basis + WKS, {tag}", run_theirs_same)
    table(f"3. mmbuild vs pyFM, two different symmetric faces, {len(v1)} / {len(v2)} vertices, k = 30",
          ("method", "total s", "map / p2p / ZoomOut s", "NN p2p mean / p95 (mm)", "after ZoomOut to 60",
           "correct side"), rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--vertices", type=int, default=50000)
    ap.add_argument("--shapes", type=int, default=10)
    ap.add_argument("--pyfm-vertices", type=int, default=8000)
    ap.add_argument("--parts", default="123", help="which parts to run, e.g. 13")
    ap.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")
    a = ap.parse_args(argv)
    if a.quick:
        a.vertices, a.shapes, a.pyfm_vertices = 5000, 4, 3000
    if "1" in a.parts:
        part_pair(a.vertices)
    if "2" in a.parts:
        part_group(a.shapes, 5000 if not a.quick else 2500)
    if "3" in a.parts:
        part_pyfm(a.pyfm_vertices)


if __name__ == "__main__":
    main()
