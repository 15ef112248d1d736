"""Functional maps (mmbuild.correspond.fmaps) on synthetic face-like height fields with known correspondence.

Every test surface is ``z = h(x, y)`` over the same ellipse, triangulated from a fresh
jittered point set (scipy Delaunay), so two meshes of it have different vertices and
densities but the ground-truth correspondence is known: the point with the same
``(x, y)``.  Errors are measured in millimetres in that ``(x, y)`` parameter plane.
"""

import numpy as np
import pytest
from scipy.spatial import Delaunay
from sklearn.neighbors import KDTree

from mmbuild.correspond import fmaps as fm
from mmbuild.correspond.descriptors import hks, wks
from mmbuild.correspond.fmaps import pointmaps
from mmbuild.errors import InputError
from mmbuild.geometry.laplacian import eigenbasis

AX, AY = 70.0, 85.0          # half axes of the face ellipse (mm)
K_BASIS = 60


# --------------------------------------------------------------------------- test surfaces

def _g(x, y, x0, y0, sx, sy):
    return np.exp(-0.5 * (((x - x0) / sx) ** 2 + ((y - y0) / sy) ** 2))


def face_height(x, y, *, nose=22.0, eye=9.0, lips=6.0, bump=0.0):
    """A face-like relief, bilaterally symmetric in x unless ``bump`` (a right-cheek bump)."""
    z = -(x ** 2) / 180.0 - (y ** 2) / 320.0
    z = z + nose * _g(x, y, 0, -2, 7, 18) + 6 * _g(x, y, 0, -14, 9, 6)
    z = z - eye * (_g(x, y, -30, 22, 11, 9) + _g(x, y, 30, 22, 11, 9))
    z = z + 5 * (_g(x, y, -30, 38, 16, 5) + _g(x, y, 30, 38, 16, 5))
    z = z + lips * _g(x, y, 0, -33, 17, 6) + 8 * _g(x, y, 0, -62, 20, 10)
    z = z + 7 * (_g(x, y, -38, -5, 12, 12) + _g(x, y, 38, -5, 12, 12))
    return z + bump * _g(x, y, 32, -25, 10, 10)


def face_mesh(spacing, seed, **shape):
    """Jittered hexagonal sampling of the ellipse, Delaunay, faces counter-clockwise from +z."""
    rng = np.random.default_rng(seed)
    h = spacing * np.sqrt(3) / 2
    rows = []
    for r, y in enumerate(np.arange(-AY, AY + h, h)):
        xs = np.arange(-AX, AX + spacing, spacing) + (spacing / 2 if r % 2 else 0)
        rows.append(np.stack([xs, np.full_like(xs, y)], 1))
    pts = np.concatenate(rows) + rng.uniform(-0.3, 0.3, (sum(len(r) for r in rows), 2)) * spacing
    pts = pts[(pts[:, 0] / AX) ** 2 + (pts[:, 1] / AY) ** 2 < (1 - 0.6 * spacing / AX) ** 2]
    nb = int(2 * np.pi * np.sqrt((AX ** 2 + AY ** 2) / 2) / spacing)
    t = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(nb) / nb
    xy = np.concatenate([np.stack([AX * np.cos(t), AY * np.sin(t)], 1), pts])
    tri = Delaunay(xy).simplices.astype(np.int64)
    a, b, c = xy[tri[:, 0]], xy[tri[:, 1]], xy[tri[:, 2]]
    cw = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]) < 0
    tri[cw] = tri[cw][:, [0, 2, 1]]
    return np.column_stack([xy, face_height(xy[:, 0], xy[:, 1], **shape)]), tri


class Shape:
    def __init__(self, vertices, faces, xy=None, landmarks=False):
        self.v, self.f = vertices, faces
        self.xy = vertices[:, :2] if xy is None else xy          # parameter-plane position
        self.b = eigenbasis(vertices, faces, k=K_BASIS)
        F = [hks(self.b), wks(self.b)]
        if landmarks:   # smooth landmark functions (as geodesic-distance landmarks would be)
            lm = np.array([[-30, 22], [30, 22], [0, -14], [-18, -33], [18, -33], [0, -62],
                           [-38, -5], [38, -5]])
            F.append(np.exp(-(np.linalg.norm(self.xy[:, None] - lm[None], axis=2) / 20.0) ** 2))
        self.F = np.hstack(F)


def fmap(s1, s2, **kw):
    kw.setdefault("faces_1", s1.f)
    kw.setdefault("faces_2", s2.f)
    return fm.pairwise_map(s1.b.evals, s1.b.evecs, s1.b.mass, s1.F,
                           s2.b.evals, s2.b.evecs, s2.b.mass, s2.F, **kw)


def p2p_error(p2p_21, s1, s2):
    """Distance (mm, parameter plane) from each matched point to the true one."""
    return np.linalg.norm(s1.xy[p2p_21] - s2.xy, axis=1)


def correct_side(p2p_21, s1, s2, margin=5.0):
    """Fraction of vertices of mesh 2 (|x| > margin) matched to the correct left/right half."""
    keep = np.abs(s2.xy[:, 0]) > margin
    return float(np.mean(np.sign(s1.xy[p2p_21, 0][keep]) == np.sign(s2.xy[keep, 0])))


@pytest.fixture(scope="module")
def same_face():
    """One symmetric face, remeshed at two densities (an isometric pair)."""
    return Shape(*face_mesh(3.2, 100)), Shape(*face_mesh(2.7, 200))


@pytest.fixture(scope="module")
def two_faces():
    """Two different symmetric faces (non-isometric), different meshes."""
    return (Shape(*face_mesh(3.2, 102, nose=20.6, eye=11.4, lips=4.2)),
            Shape(*face_mesh(2.7, 202, nose=26.5, eye=8.3, lips=7.4)))


@pytest.fixture(scope="module")
def group():
    rng = np.random.default_rng(0)
    out = []
    for i in range(5):
        shape = dict(nose=22 * (1 + 0.2 * rng.standard_normal()), eye=9 * (1 + 0.2 * rng.standard_normal()),
                     lips=6 * (1 + 0.2 * rng.standard_normal()), bump=6.0)
        out.append(Shape(*face_mesh(rng.uniform(3.0, 3.6), 10 + i, **shape), landmarks=True))
    return out


# --------------------------------------------------------------------------- operators

def test_orientation_operator_is_exact_on_a_plane_and_flips_with_winding():
    v, f = face_mesh(6.0, 0)
    v = v.copy()
    v[:, 2] = 0.0                                   # the plane z = 0, normal +z
    x, y = v[:, 0], v[:, 1]
    area = 0.5 * np.abs(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, 2])
    lumped = np.bincount(f.ravel(), np.repeat(area / 3, 3), minlength=len(v))
    phi = np.column_stack([np.ones_like(x), x, y, x * y])
    O = fm.orientation_operators(phi, f, np.column_stack([x, y]))
    integral = phi.T @ lumped                        # int phi_i dA (lumped, as in the operator)
    # g = x: X -> <z x grad x, grad X> = dX/dy, so d/dy of (1, x, y) is (0, 0, 1)
    scale = np.abs(O).max()                          # round-off reference
    assert np.abs(O[0][:, 0]).max() < 1e-12 * scale
    assert np.abs(O[0][:, 1]).max() < 1e-12 * scale
    assert np.allclose(O[0][:, 2], integral, rtol=1e-12, atol=1e-12 * scale)
    # g = y: X -> -dX/dx
    assert np.allclose(O[1][:, 1], -integral, rtol=1e-12, atol=1e-12 * scale)
    assert np.abs(O[1][:, 2]).max() < 1e-12 * scale
    # reversing the winding (a reflection) negates every operator
    assert np.allclose(fm.orientation_operators(phi, f[:, ::-1], np.column_stack([x, y])), -O,
                       rtol=1e-12, atol=1e-12 * scale)


def test_descriptor_coefficients_normalise_each_function(same_face):
    s = same_face[0]
    A = fm.descriptor_coefficients(s.b.evecs, s.b.mass, 5.0 * s.F[:, :3])
    # unit L2 norm on the mesh; the truncated expansion keeps at most that much energy
    norms = np.linalg.norm(A, axis=0)
    assert np.all(norms <= 1 + 1e-9) and np.all(norms > 0.99)
    raw = fm.descriptor_coefficients(s.b.evecs, s.b.mass, s.F[:, 0], normalize=False)
    assert np.allclose(raw[:, 0], s.b.project(s.F[:, 0]))


# --------------------------------------------------------------------------- pairwise maps

def test_identity_pair_gives_signed_identity_and_exact_p2p(same_face):
    s1 = same_face[0]
    rng = np.random.default_rng(7)
    perm = rng.permutation(len(s1.v))                # vertex i of mesh 2 is vertex perm[i] of mesh 1
    inv = np.argsort(perm)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    R = q * np.sign(np.linalg.det(q))                # proper rotation
    v2 = s1.v[perm] @ R.T + [10.0, -5.0, 30.0]
    s2 = Shape(v2, inv[s1.f], xy=s1.xy[perm])
    signs = rng.choice([-1.0, 1.0], K_BASIS)
    signs[0] = 1.0
    basis2 = s2.b
    s2.b = type(basis2)(basis2.evals, basis2.evecs * signs, basis2.mass, basis2.stiffness)
    for kw in ({}, {"w_orient": 0.0}):
        C = fmap(s1, s2, **kw)
        assert C.shape == (30, 30)
        assert np.abs(C - np.diag(signs[:30])).max() < 1e-4      # eigensolver tolerance 1e-6
        p2p = fm.p2p_from_fmap(C, s1.b.evecs, s2.b.evecs)
        assert np.array_equal(p2p, perm)
        assert np.array_equal(fm.p2p_from_fmap(C, s1.b.evecs, s2.b.evecs, adjoint=True), perm)
    i1, i2 = fm.mutual_nearest(C, s1.b.evecs, s2.b.evecs)
    assert np.array_equal(i2, np.arange(len(perm))) and np.array_equal(i1, perm)


def test_fmap_from_p2p_direction_and_function_transfer(same_face):
    s1, s2 = same_face
    gt_21 = KDTree(s1.xy).query(s2.xy)[1][:, 0]      # ground truth: nearest (x, y) on mesh 1
    C = fm.fmap_from_p2p(gt_21, s1.b.evecs, s2.b.evecs, s2.b.mass, k=(30, 40))
    assert C.shape == (40, 30)                        # (k2, k1): functions on 1 -> functions on 2
    # a smooth function of position moves with the map: coefficients on 1 -> on 2
    f1 = np.cos(s1.xy[:, 0] / 40.0) + s1.xy[:, 1] / 85.0
    f2_true = np.cos(s2.xy[:, 0] / 40.0) + s2.xy[:, 1] / 85.0
    f2 = s2.b.evecs[:, :40] @ (C @ s1.b.project(f1)[:30])
    f2_direct = s2.b.evecs[:, :40] @ s2.b.project(f2_true)[:40]   # best achievable in 40 functions
    assert np.sqrt(np.mean((f2 - f2_true) ** 2)) < 2 * np.sqrt(np.mean((f2_direct - f2_true) ** 2)) + 0.01
    # and the point map comes back from it (nearest neighbours in the spectral embedding)
    p2p = fm.p2p_from_fmap(C, s1.b.evecs, s2.b.evecs)
    assert np.median(p2p_error(p2p, s1, s2)) < 2.0


def test_remeshed_pair_dense_accuracy_and_zoomout(same_face):
    s1, s2 = same_face
    floor = np.linalg.norm(s1.xy[KDTree(s1.xy).query(s2.xy)[1][:, 0]] - s2.xy, axis=1)
    C = fmap(s1, s2)
    err = p2p_error(fm.p2p_from_fmap(C, s1.b.evecs, s2.b.evecs), s1, s2)
    zo = fm.zoomout(C, s1.b.evecs, s2.b.evecs, s2.b.mass)
    assert zo.C_21.shape == (K_BASIS, K_BASIS)
    err_zo = p2p_error(zo.p2p_21, s1, s2)
    diameter = 2 * AY
    # measured (mean / 95th percentile, mm): NN 1.28 / 2.40, ZoomOut 1.27 / 2.31, spectral
    # ICP 1.28 / 2.36; the floor (nearest vertex of mesh 1 to the true point) is 1.20 / 2.01
    assert err.mean() < 1.6 and np.percentile(err, 95) < 3.0
    assert err.mean() / diameter < 0.01
    assert err_zo.mean() < err.mean() and err_zo.mean() < 1.5 and np.percentile(err_zo, 95) < 2.8
    assert err_zo.mean() < floor.mean() + 0.2
    icp = fm.spectral_icp(C, s1.b.evecs, s2.b.evecs, s2.b.mass)
    assert p2p_error(icp.p2p_21, s1, s2).mean() <= err.mean() + 0.02
    # ZoomOut on a vertex subset (then one dense point map) is close to the dense one
    zs = fm.zoomout(C, s1.b.evecs, s2.b.evecs, s2.b.mass, n_samples=1000, step=3)
    assert zs.C_21.shape == (K_BASIS, K_BASIS) and zs.n_iter == 10
    assert p2p_error(zs.p2p_21, s1, s2).mean() < err_zo.mean() + 0.3


def test_no_left_right_flip_on_symmetric_faces(two_faces):
    """HKS/WKS are symmetric: alone they cannot tell left from right; the orientation term can."""
    s1, s2 = two_faces
    plain = fmap(s1, s2, w_orient=0.0)
    p_plain = fm.p2p_from_fmap(plain, s1.b.evecs, s2.b.evecs)
    assert correct_side(p_plain, s1, s2) < 0.8          # the ambiguity is real (measured 0.13)
    C = fmap(s1, s2)                                    # faces given: orientation term on
    p = fm.p2p_from_fmap(C, s1.b.evecs, s2.b.evecs)
    zo = fm.zoomout(C, s1.b.evecs, s2.b.evecs, s2.b.mass)
    assert correct_side(p, s1, s2) > 0.95 and correct_side(zo.p2p_21, s1, s2) > 0.95
    # measured: 1.000 / 1.000; mean error 3.06 mm (NN) -> 1.38 (ZoomOut); spectral ICP 1.40
    err = p2p_error(p, s1, s2).mean()
    err_zo = p2p_error(zo.p2p_21, s1, s2).mean()
    assert err_zo < 2.0 and err_zo < 0.6 * err
    # mirrored winding on one mesh asks for an orientation-reversing map: everything flips
    Cr = fmap(s1, s2, faces_2=s2.f[:, ::-1])
    assert correct_side(fm.p2p_from_fmap(Cr, s1.b.evecs, s2.b.evecs), s1, s2) < 0.05


def test_pairwise_map_is_the_exact_minimiser(two_faces):
    s1, s2 = two_faces
    C = fmap(s1, s2, w_orient=0.0, k=(20, 25))
    assert C.shape == (25, 20)
    A1 = fm.descriptor_coefficients(s1.b.evecs, s1.b.mass, s1.F, k=20)
    A2 = fm.descriptor_coefficients(s2.b.evecs, s2.b.mass, s2.F, k=25)
    e0 = fm.fmap_energy(C, A1, A2, s1.b.evals, s2.b.evals)["total"]
    rng = np.random.default_rng(3)
    for _ in range(5):                                   # no perturbation lowers the energy
        D = rng.standard_normal(C.shape)
        for h in (1e-3, 1e-5):
            assert fm.fmap_energy(C + h * D, A1, A2, s1.b.evals, s2.b.evals)["total"] > e0


# --------------------------------------------------------------------------- groupwise maps

def _cycle_error(G):
    s = G.n_shapes
    eye = np.eye(G.k)
    return max(np.abs(G.C(i, j) @ G.C(j, k) @ G.C(k, i) - eye).max()
               for i in range(s) for j in range(s) for k in range(s))


def _eq8(G, evals, coefs, alpha):
    """Equation 8 summed over ordered pairs, recomputed from the public maps."""
    k = G.k
    lam = np.stack([e[:k] for e in evals])
    lam = lam / lam.max()
    t = coefs[0].shape[1]
    e = 0.0
    for i in range(G.n_shapes):
        for j in range(G.n_shapes):
            if i != j:
                C = G.C(i, j)
                e += np.sum((C @ coefs[j][:k] - coefs[i][:k]) ** 2) / t
                e += alpha * np.sum((lam[i][:, None] * C - C * lam[j][None, :]) ** 2)
    return e


def test_groupwise_recovers_exact_consistent_maps():
    """Coefficients P_i A_0 with P_i orthogonal and commuting with the (shared) spectrum.

    The eigenvalues come in equal pairs, so rotations inside a pair and sign flips (the
    ambiguities of an eigenbasis) commute with it: the true maps C_ij = P_i P_j^T make
    both terms of equation 8 vanish and must be recovered by both variants.
    """
    rng = np.random.default_rng(0)
    lam = np.array([0.0, 0.3, 0.3, 0.5, 0.5, 0.8, 0.8, 1.0])
    k, t, s = lam.size, 40, 4

    def rot(a):
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    P = [np.eye(k)]
    for _ in range(s - 1):
        p = np.zeros((k, k))
        p[0, 0], p[7, 7] = 1.0, rng.choice([-1.0, 1.0])
        for b in (1, 3, 5):
            p[b:b + 2, b:b + 2] = rot(rng.uniform(0, 2 * np.pi)) @ np.diag(rng.choice([-1.0, 1.0], 2))
        P.append(p)
    A0 = rng.standard_normal((k, t))
    coefs = [p @ A0 for p in P]                          # shape i's coefficients
    variants = ({"orthonormal": False}, {"orthonormal": True}, {"orthonormal": True, "init": "all_references"})
    for kw in variants:
        G = fm.groupwise_maps([lam] * s, coefs, k=k, **kw)
        for i in range(s):
            for j in range(s):
                assert np.abs(G.C(i, j) - P[i] @ P[j].T).max() < 1e-6
        assert abs(G.energy) < 1e-10


def test_groupwise_maps_prior_resolves_what_descriptors_leave_open():
    """No descriptor excites basis function 7, whose sign differs between shapes (like the
    left/right symmetry of faces): equation 8 cannot tell the sign; a prior of noisy
    pairwise maps can, and the maps stay cycle-consistent."""
    rng = np.random.default_rng(1)
    lam = np.linspace(0.0, 1.0, 8)
    k, t, s = lam.size, 30, 4
    P = [np.eye(k)] + [np.diag(np.r_[np.ones(7), -1.0]) if i % 2 else np.eye(k) for i in range(1, s)]
    A0 = rng.standard_normal((k, t))
    A0[7] = 0.0
    coefs = [p @ A0 for p in P]
    prior = np.stack([P[0] @ p.T for p in P])                 # C_0j = P_0 P_j^T
    prior = prior + 0.05 * rng.standard_normal(prior.shape)
    for orth in (False, True):
        plain = fm.groupwise_maps([lam] * s, coefs, k=k, orthonormal=orth)
        G = fm.groupwise_maps([lam] * s, coefs, k=k, orthonormal=orth, maps_prior=prior, maps_weight=0.1)
        assert abs(plain.C(0, 1)[7, 7] - (-1.0)) > 0.5          # left open without the prior
        for i in range(s):
            for j in range(s):
                assert np.abs(G.C(i, j) - P[i] @ P[j].T).max() < 0.1
        assert _cycle_error(G) < 1e-8
    with pytest.raises(ValueError, match=r"maps_prior: must have shape \(4, >= 8, >= 8\)"):
        fm.groupwise_maps([lam] * s, coefs, k=k, maps_prior=prior[:3])


def test_groupwise_cycles_are_identity(group):
    evals = [g.b.evals for g in group]
    coefs = [fm.descriptor_coefficients(g.b.evecs, g.b.mass, g.F) for g in group]
    G = fm.groupwise_maps(evals, coefs, k=30)
    assert not G.orthonormal and G.T.shape == (5, 30, 30)
    assert np.array_equal(G.T[0], np.eye(30))
    assert _cycle_error(G) < 1e-8
    assert np.abs(G.C(1, 3) @ G.C(3, 1) - np.eye(30)).max() < 1e-8
    assert np.isclose(G.energy, _eq8(G, evals, coefs, 1.0), rtol=1e-8)

    O = fm.groupwise_maps(evals, coefs, k=30, orthonormal=True)
    assert O.orthonormal and O.converged
    assert _cycle_error(O) < 1e-8
    for i in range(5):
        assert np.abs(O.T[i].T @ O.T[i] - np.eye(30)).max() < 1e-8
        for j in range(5):
            C = O.C(i, j)
            assert np.abs(C.T @ C - np.eye(30)).max() < 1e-8
    # the objective of eq. 8 recomputed from the maps equals the optimiser's, and it
    # decreased monotonically from the initialisation (the polar factor of the
    # unconstrained solution)
    assert np.isclose(O.energy, _eq8(O, evals, coefs, 1.0), rtol=1e-8)
    assert np.isclose(O.history[-1], O.energy, rtol=1e-8)
    assert np.all(np.diff(O.history) <= 1e-12 * O.history[0]) and O.energy < O.history[0]
    assert O.grad_norm < 1e-4
    # the reference is only a gauge for the orthonormal objective: another one gives the same maps
    O2 = fm.groupwise_maps(evals, coefs, k=30, orthonormal=True, reference=2)
    assert np.isclose(O2.energy, O.energy, rtol=1e-8)
    assert max(np.abs(O2.C(i, j) - O.C(i, j)).max() for i in range(5) for j in range(5)) < 1e-3
    # the problem is not convex (section 3.3): from the identity the optimiser stops in a
    # worse local minimum than from the unconstrained solution (measured 0.271 vs 0.187)
    assert fm.groupwise_maps(evals, coefs, k=30, orthonormal=True, init="identity").energy > O.energy


def test_groupwise_maps_give_accurate_point_maps(group):
    evals = [g.b.evals for g in group]
    coefs = [fm.descriptor_coefficients(g.b.evecs, g.b.mass, g.F) for g in group]
    O = fm.groupwise_maps(evals, coefs, k=30, orthonormal=True)
    errs = []
    for j in range(1, 5):
        for a, b in ((0, j), (j, 0)):
            p = fm.p2p_from_fmap(O.C(b, a), group[a].b.evecs, group[b].b.evecs)
            errs.append(p2p_error(p, group[a], group[b]).mean())
    # measured: 1.2-3.0 mm mean on 3.0-3.6 mm meshes of different faces
    assert max(errs) < 4.5 and np.mean(errs) < 3.0


# --------------------------------------------------------------------------- feature filtering

def test_fmap_distance_test_removes_planted_wrong_matches(same_face):
    s1, s2 = same_face
    C = fm.zoomout(fmap(s1, s2), s1.b.evecs, s2.b.evecs, s2.b.mass, k_final=40).C_21
    rng = np.random.default_rng(1)
    y = rng.choice(len(s2.v), 300, replace=False)
    x_true = KDTree(s1.xy).query(s2.xy[y])[1][:, 0]
    # planted wrong matches: far away, and the mirror-image point (a left/right swap)
    x_far = np.array([rng.choice(np.flatnonzero(np.linalg.norm(s1.xy - s2.xy[i], axis=1) > 30)) for i in y])
    mirror = s2.xy[y] * [-1.0, 1.0]
    far_from_axis = np.abs(s2.xy[y, 0]) > 15
    x_mirror = KDTree(s1.xy).query(mirror)[1][:, 0]
    good = fm.fmap_distance_test(C, s1.b.evecs, s2.b.evecs, x_true, y)
    far = fm.fmap_distance_test(C, s1.b.evecs, s2.b.evecs, x_far, y)
    mir = fm.fmap_distance_test(C, s1.b.evecs, s2.b.evecs, x_mirror[far_from_axis], y[far_from_axis])
    assert good.keep.mean() > 0.97
    assert far.keep.mean() < 0.02
    assert mir.keep.mean() < 0.05
    assert good.eps == far.eps and np.all(good.distance >= 0)
    # the same threshold as a search region: it holds the true match and few vertices
    regions = fm.fmap_region(C, s1.b.evecs, s2.b.evecs, x_true[:50])
    assert np.mean([y[i] in r for i, r in enumerate(regions)]) > 0.95
    assert np.median([len(r) for r in regions]) < 0.05 * len(s2.v)


def test_cycle_consistent_keeps_only_closed_triangles():
    rng = np.random.default_rng(0)
    n = 200
    t12, t23 = rng.permutation(n), rng.permutation(n)   # true maps 1->2, 2->3
    t13 = t23[t12]
    a = rng.choice(n, 60, replace=False)
    m12 = (a, t12[a].copy())
    m23 = (t12[a], t23[t12[a]].copy())
    m13 = (a, t13[a].copy())
    m12[1][:5] = (m12[1][:5] + 1) % n                    # 5 corrupted 1->2 matches
    m13[1][10:13] = (m13[1][10:13] + 7) % n              # 3 corrupted 1->3 matches
    res = fm.cycle_consistent(m12, m23, m13)
    expect = np.ones(60, dtype=bool)
    expect[:5] = False
    expect[10:13] = False
    assert np.array_equal(res.keep_12, expect)
    assert np.array_equal(res.keep_13, expect)
    # 2->3 matches from corrupted 1->2 matches are orphaned: no cycle uses them
    assert np.array_equal(res.keep_23, expect)
    # a (p, 2) array works too, and a closure tolerance on mesh 3 positions accepts near misses
    v3 = np.zeros((n, 3))
    v3[:, 0] = np.arange(n)                              # vertex c of mesh 3 at x = c
    c_true = t13[a]
    shifted = np.where(c_true < n - 1, c_true + 1, c_true - 1)
    near = (a, np.where(np.arange(60) < 20, shifted, c_true))   # first 20 land on a neighbour
    exact = fm.cycle_consistent(np.column_stack(m12), m23, near)
    loose = fm.cycle_consistent(m12, m23, near, vertices_3=v3, tol=1.0)
    assert np.array_equal(exact.keep_12, np.arange(60) >= 20)
    assert np.array_equal(loose.keep_12, np.arange(60) >= 5)


def test_mutual_p2p_marks_unreliable_vertices(two_faces):
    s1, s2 = two_faces
    C = fmap(s1, s2)
    p = fm.p2p_from_fmap(C, s1.b.evecs, s2.b.evecs)
    pm = fm.p2p_from_fmap(C, s1.b.evecs, s2.b.evecs, mutual=True)
    i1, i2 = fm.mutual_nearest(C, s1.b.evecs, s2.b.evecs)
    assert np.array_equal(np.flatnonzero(pm >= 0), i2) and np.array_equal(pm[i2], i1)
    assert np.array_equal(p[i2], i1) and 0 < len(i2) < len(s2.v)
    # mutual matches are the more reliable ones
    err = p2p_error(p, s1, s2)
    assert err[i2].mean() < err.mean()


def test_mesh_guided_p2p_matches_exact_nearest_neighbours(two_faces, monkeypatch):
    """The mesh-guided search (used on large meshes) against exact nearest neighbours."""
    s1, s2 = two_faces
    C = fmap(s1, s2)
    for k, C_k in ((30, C), (60, fm.zoomout(C, s1.b.evecs, s2.b.evecs, s2.b.mass).C_21)):
        exact = fm.p2p_from_fmap(C_k, s1.b.evecs, s2.b.evecs, faces_1=s1.f, faces_2=s2.f)
        monkeypatch.setattr(pointmaps, "_GRAPH_PAIRS", 0)   # force the guided search on these small meshes
        guided = fm.p2p_from_fmap(C_k, s1.b.evecs, s2.b.evecs, faces_1=s1.f, faces_2=s2.f)
        monkeypatch.undo()
        same = np.mean(guided == exact)
        # the guided match is never nearer than the exact one, and rarely farther
        emb1, emb2 = s1.b.evecs[:, :k] @ C_k.T, s2.b.evecs[:, :k]
        d_exact = np.linalg.norm(emb1[exact] - emb2, axis=1)
        d_guided = np.linalg.norm(emb1[guided] - emb2, axis=1)
        assert np.all(d_guided >= d_exact - 1e-12)
        off = np.linalg.norm(s1.v[guided] - s1.v[exact], axis=1)
        print(f"\nguided p2p, k={k}: {100 * same:.2f} % identical, mean {off.mean():.3f} mm from exact")
        assert same > 0.97 and off.mean() < 0.2
        # the point-map error is as good as the exact one's
        assert p2p_error(guided, s1, s2).mean() < p2p_error(exact, s1, s2).mean() + 0.05
    with pytest.raises(InputError, match="faces_2"):
        fm.p2p_from_fmap(C, s1.b.evecs, s2.b.evecs, faces_1=s1.f)


def test_mesh_guided_p2p_handles_disconnected_pieces(two_faces, monkeypatch):
    """Vertices in pieces of mesh 2 that hold no seed vertex are matched exactly."""
    s1, s2 = two_faces
    C = fmap(s1, s2)
    rng = np.random.default_rng(4)
    n2 = len(s2.v)
    # two small separate pieces (a triangle and a quad) with embeddings copied from random vertices
    src = rng.choice(n2, 7, replace=False)
    e2 = np.vstack([s2.b.evecs, s2.b.evecs[src] + 1e-4 * rng.standard_normal((7, s2.b.evecs.shape[1]))])
    f2 = np.vstack([s2.f, [[n2, n2 + 1, n2 + 2]], [[n2 + 3, n2 + 4, n2 + 5], [n2 + 3, n2 + 5, n2 + 6]]])
    exact = fm.p2p_from_fmap(C, s1.b.evecs, e2)
    monkeypatch.setattr(pointmaps, "_GRAPH_PAIRS", 0)
    guided = fm.p2p_from_fmap(C, s1.b.evecs, e2, faces_1=s1.f, faces_2=f2)
    assert guided.shape == (n2 + 7,)
    assert np.array_equal(guided[n2:], exact[n2:])
    assert np.mean(guided == exact) > 0.97


# --------------------------------------------------------------------------- validation

def test_bad_inputs_name_the_argument(same_face):
    s1, s2 = same_face
    b1, b2 = s1.b, s2.b
    with pytest.raises(InputError, match="F_2"):
        fm.pairwise_map(b1.evals, b1.evecs, b1.mass, s1.F, b2.evals, b2.evecs, b2.mass, s2.F[:, :5])
    with pytest.raises(InputError, match="w_orient"):
        fm.pairwise_map(b1.evals, b1.evecs, b1.mass, s1.F, b2.evals, b2.evecs, b2.mass, s2.F, w_orient=1.0)
    with pytest.raises(InputError, match="evecs_1"):
        fm.pairwise_map(b1.evals, b1.evecs[:, :10], b1.mass, s1.F, b2.evals, b2.evecs, b2.mass, s2.F)
    with pytest.raises(InputError, match="p2p_21"):
        fm.fmap_from_p2p(np.zeros(5, dtype=np.int64), b1.evecs, b2.evecs, b2.mass)
    with pytest.raises(InputError, match="p2p_21"):
        fm.fmap_from_p2p(np.full(len(s2.v), len(s1.v)), b1.evecs, b2.evecs, b2.mass)
    with pytest.raises(InputError, match="k_final"):
        fm.zoomout(np.eye(30), b1.evecs, b2.evecs, b2.mass, k_final=80)
    with pytest.raises(InputError, match="coefs"):
        fm.groupwise_maps([b1.evals, b2.evals], [np.zeros((30, 4)), np.zeros((30, 5))])
    with pytest.raises(InputError, match="idx_2"):
        fm.fmap_distance_test(np.eye(30), b1.evecs, b2.evecs, np.arange(3), np.arange(4))
