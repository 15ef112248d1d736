"""Texture feature matches filtered by functional maps (mmbuild.correspond.matches, "Functional Faces" sec. 5).

Three synthetic scans of one person (same identity, same skin texture) in three
expressions -- neutral, smile, brow raise -- each freshly remeshed (~9k vertices) and
randomly posed, unwrapped into the shared reference layout at 512 x 512. Ground truth:
a matched pixel's canonical ``st`` is interpolated from the scan's per-vertex ``st``
through the face and barycentrics under it; the error of a match is the distance (mm)
between its two ends evaluated on one common face (the neutral mean face).
"""

import numpy as np
import pytest

from mmbuild.build import reference_layout
from mmbuild.correspond import matches as mt
from mmbuild.correspond.transfer import spectrum, transfer_landmarks
from mmbuild.datasets import synth
from mmbuild.errors import InputError
from mmbuild.uv.scan import unwrap_scan

EXPRESSIONS = [None, [0.0, 0.8], [0.0, 0.0, 0.8]]      # neutral, smile, brow raise
RELAXED = dict(ratio=0.95, contrast_threshold=0.01)    # section 5: "relax ... yielding noisy matches"
OUTLIER_MM = 5.0


class Scan:
    def __init__(self, face, images, spec):
        self.face, self.mesh, self.images, self.spec = face, face.mesh, images, spec
        self.evecs = spec.basis.evecs

    def st_at(self, pix):
        """Ground-truth st (p, 2) under (x, y) pixel positions (all on covered pixels)."""
        col = np.floor(pix[:, 0] + 0.5).astype(int)
        row = np.floor(pix[:, 1] + 0.5).astype(int)
        fid = self.images.raster.face_id[row, col]
        assert (fid >= 0).all()
        bary = self.images.raster.bary[row, col].astype(np.float64)
        return np.einsum("pk,pkd->pd", bary, self.face.st[self.mesh.faces[fid]])


def error_mm(st_a, st_b):
    """Distance between two canonical coordinates on the neutral mean face."""
    return np.linalg.norm(synth.evaluate(st_a) - synth.evaluate(st_b), axis=1)


def pix_error(a, pix_a, b, pix_b):
    return error_mm(a.st_at(pix_a), b.st_at(pix_b))


@pytest.fixture(scope="module")
def scans(gl_rasteriser):
    identity = np.random.default_rng(5).standard_normal(8)
    layout = reference_layout("cylindrical")
    out = []
    for i, e in enumerate(EXPRESSIONS):
        face = synth.make_face(identity=identity, expression=e, n_vertices=9000, seed=10 + i, pose="random",
                               name=f"s{i}")
        images = unwrap_scan(face.mesh, size=512, layout=layout, rasteriser=gl_rasteriser)
        out.append(Scan(face, images, spectrum(face.mesh)))
    return out


@pytest.fixture(scope="module")
def fmaps(scans):
    """C[(a, b)]: functions on scan a -> functions on scan b (pairwise map, section 4)."""
    C = {}
    for a, b in [(0, 1), (1, 2), (0, 2)]:
        res = transfer_landmarks(scans[b].mesh, [scans[a].mesh.replace(landmarks=None)],
                                 spectra=[scans[b].spec, scans[a].spec])
        C[a, b] = res[0].C_rs
    return C


def raw(scans, a, b, **kw):
    A, B = scans[a], scans[b]
    p_a, p_b = mt.sift_matches(A.images.texture, A.images.mask, B.images.texture, B.images.mask, **kw)
    v_a, ok_a = mt.pixels_to_vertices(A.images, p_a, A.mesh.faces)
    v_b, ok_b = mt.pixels_to_vertices(B.images, p_b, B.mesh.faces)
    return p_a, p_b, v_a, v_b, ok_a & ok_b


# --------------------------------------------------------------------------- pieces

def test_match_descriptors_mutual_and_ratio():
    rng = np.random.default_rng(0)
    d1 = rng.normal(size=(200, 128)).astype(np.float32)
    perm = rng.permutation(200)
    d2 = d1[perm] + rng.normal(scale=0.05, size=(200, 128)).astype(np.float32)
    i1, i2 = mt.match_descriptors(d1, d2)
    assert np.array_equal(i1, np.arange(200)) and np.array_equal(perm[i2], i1)
    # an ambiguous copy of feature 7 in set 2 fails the ratio test (both directions)
    d2b = np.vstack([d2, d1[7] + rng.normal(scale=0.05, size=128).astype(np.float32)])
    i1, i2 = mt.match_descriptors(d1, d2b)
    assert 7 not in i1 and len(i1) == 199
    assert 7 in mt.match_descriptors(d1, d2b, ratio=1.0)[0]
    # mutual: two features of set 1 whose nearest is the same feature of set 2 -> at most one match
    i1, i2 = mt.match_descriptors(np.vstack([d1[:1], d1[:1] + 0.2]), d1[:1], ratio=1.0)
    assert np.array_equal(i1, [0]) and np.array_equal(i2, [0])
    # two identical candidates are ambiguous (ratio 1), not a perfect match
    assert 7 not in mt.match_descriptors(d1, np.vstack([d2, d2[perm == 7]]))[0]
    e1, e2 = mt.match_descriptors(np.zeros((0, 128)), d2)
    assert e1.shape == e2.shape == (0,)


def test_sift_on_identical_images_matches_each_feature_to_itself(scans):
    im = scans[0].images
    p1, p2 = mt.sift_matches(im.texture, im.mask, im.texture, im.mask)
    assert len(p1) > 300
    # duplicated keypoints (one location, two orientations) are ambiguous and drop out;
    # every remaining one is matched to itself
    assert np.array_equal(p1, p2)
    # all inside the eroded mask
    col, row = np.round(p1).astype(int).T
    assert im.mask[row, col].all()


def test_pixels_to_vertices_picks_the_nearest_corner_of_the_covering_face(scans):
    s = scans[1]
    r = s.images.raster
    rows, cols = np.nonzero(s.images.mask)
    pick = np.random.default_rng(2).choice(len(rows), 2000, replace=False)
    pix = np.column_stack([cols[pick], rows[pick]]).astype(float) + 0.3     # rounds to the same pixel
    vid, ok = mt.pixels_to_vertices(s.images, pix, s.mesh.faces)
    assert ok.all()
    fid = r.face_id[rows[pick], cols[pick]]
    b = r.bary[rows[pick], cols[pick]]
    assert np.array_equal(vid, s.mesh.faces[fid, np.argmax(b, axis=1)])
    # the vertex is within a triangle of the pixel's surface point (ground truth, mm)
    err = error_mm(s.face.st[vid], s.st_at(pix))
    assert np.median(err) < 2.0 and err.max() < 6.0
    # outside the image, on uncovered pixels, or NaN: invalid, -1
    empty = np.argwhere(~s.images.mask)[0]
    bad = np.array([[-3.0, 10.0], [10.0, 600.0], [empty[1], empty[0]], [np.nan, 5.0]])
    vid, ok = mt.pixels_to_vertices(s.images, bad, s.mesh.faces)
    assert not ok.any() and (vid == -1).all()


# --------------------------------------------------------------------------- equation 9

def test_equation9_removes_wrong_matches(scans, fmaps):
    A, B = scans[0], scans[1]                       # neutral vs smile
    C = fmaps[0, 1]
    p_a, p_b, v_a, v_b, on = raw(scans, 0, 1, **RELAXED)
    # keypoints sit inside the eroded masks of both images: all land on the meshes
    assert on.all()
    err = pix_error(A, p_a, B, p_b)
    keep = mt.filter_matches(C, A.evecs, B.evecs, v_a, v_b)
    # measured: 1733 raw, mean 4.9 mm, 4.7 % > 5 mm -> 1653 kept, mean 0.39 mm, 0.1 % > 5 mm
    assert len(p_a) > 1200 and (err > OUTLIER_MM).mean() > 0.03
    assert keep.sum() > 0.9 * len(p_a)
    assert err[keep].mean() < 0.2 * err.mean() and err[keep].mean() < 0.6
    assert np.median(err[keep]) < 0.5
    assert (err[keep] > OUTLIER_MM).mean() < 0.005
    assert (err[keep] > 15.0).sum() <= 2
    assert keep[err < 2.0].mean() > 0.995           # true matches survive
    assert not keep[err > 30.0].any()
    # planted wrong matches (the scan-2 ends shuffled): rejected unless they happen to be close
    rng = np.random.default_rng(3)
    perm = rng.permutation(len(v_b))
    wrong = mt.filter_matches(C, A.evecs, B.evecs, v_a, v_b[perm])
    err_wrong = error_mm(A.face.st[v_a], B.face.st[v_b[perm]])
    assert wrong.mean() < 0.05 and not wrong[err_wrong > 20.0].any()
    # the mirror images of correct matches (a left/right swap) are rejected too
    mirror = np.column_stack([-B.face.st[v_b, 0], B.face.st[v_b, 1]])
    v_m = np.array([np.argmin(np.sum((B.face.st - m) ** 2, axis=1)) for m in mirror])
    off_axis = (np.abs(synth.evaluate(mirror)[:, 0]) > 15.0) & (err < 2.0)
    # measured 0.3 % kept (a few far out at the temples, where the map is least certain)
    assert mt.filter_matches(C, A.evecs, B.evecs, v_a[off_axis], v_m[off_axis]).mean() < 0.01


def test_reliable_matches_end_to_end(scans, fmaps):
    A, B = scans[0], scans[1]
    m = mt.reliable_matches(A.mesh, A.images, A.spec, B.mesh, B.images, B.spec, fmaps[0, 1], **RELAXED)
    assert m.n_raw >= m.n_on_mesh >= m.n_kept == len(m) > 1200
    assert m.pix_1.shape == m.pix_2.shape == (len(m), 2) and m.distance.shape == (len(m),)
    assert (m.distance < m.eps).all()
    v_1, _ = mt.pixels_to_vertices(A.images, m.pix_1, A.mesh.faces)
    assert np.array_equal(v_1, m.v_1)
    err = pix_error(A, m.pix_1, B, m.pix_2)
    assert err.mean() < 0.6 and (err > OUTLIER_MM).mean() < 0.005
    # the default (conservative) matching: fewer, equally reliable matches
    d = mt.reliable_matches(A.mesh, A.images, A.spec, B.mesh, B.images, B.spec, fmaps[0, 1])
    assert 400 < len(d) < len(m)
    assert pix_error(A, d.pix_1, B, d.pix_2).mean() < 0.6
    sub = m.select(np.arange(len(m)) < 10)
    assert len(sub) == sub.n_kept == 10 and sub.n_raw == m.n_raw
    assert np.array_equal(sub.v_2, m.v_2[:10])


# --------------------------------------------------------------------------- 3-cycles

def test_three_cycle_filter_keeps_consistent_triples(scans, fmaps):
    M = {(a, b): mt.reliable_matches(scans[a].mesh, scans[a].images, scans[a].spec, scans[b].mesh,
                                     scans[b].images, scans[b].spec, fmaps[a, b], **RELAXED)
         for a, b in [(0, 1), (1, 2), (0, 2)]}
    m12, m23, m13 = M[0, 1], M[1, 2], M[0, 2]
    cyc = mt.three_cycle_filter(m12, m23, m13)
    assert cyc.keep_12.shape == (len(m12),) and cyc.keep_13.shape == (len(m13),)
    # features are detected once per image, so most matches close a cycle exactly
    n_closed = int(cyc.keep_12.sum())
    assert n_closed > 0.4 * len(m12)
    # measured (1-2, 2-3, 1-3): 1653 / 1642 / 1631 after equation 9 with 2 / 4 / 3 over 5 mm;
    # 1226 / 1223 / 1221 close a cycle, with 1 / 1 / 2 over 5 mm (consistently wrong, <= 13.5 mm)
    for m, keep, (a, b) in [(m12, cyc.keep_12, (0, 1)), (m23, cyc.keep_23, (1, 2)), (m13, cyc.keep_13, (0, 2))]:
        err = pix_error(scans[a], m.pix_1, scans[b], m.pix_2)
        assert err[keep].mean() < 0.6 and (err[keep] > OUTLIER_MM).mean() < 0.003
        assert (err[keep] > OUTLIER_MM).sum() <= (err > OUTLIER_MM).sum()
    # planted inconsistent 1-3 matches: the scan-3 ends of 40 of them moved to other features
    rng = np.random.default_rng(4)
    closed13 = np.flatnonzero(cyc.keep_13)
    bad = rng.choice(closed13, 40, replace=False)
    v3 = m13.v_2.copy()
    v3[bad] = np.roll(v3[bad], 1)
    planted = mt.three_cycle_filter(m12, m23, (m13.v_1, v3))
    assert not planted.keep_13[bad].any()
    # the untouched consistent matches of 1-3 stay
    untouched = np.setdiff1d(closed13, bad)
    assert planted.keep_13[untouched].mean() > 0.97
    # the 1-2 matches whose cycle went through a planted 1-3 match lose it
    assert planted.keep_12.sum() < n_closed
    # a tolerant closure on scan 3 (mm) accepts near misses and still rejects the planted ones
    loose = mt.three_cycle_filter(m12, m23, (m13.v_1, v3), vertices_3=scans[2].mesh.vertices, tol=3.0)
    assert loose.keep_12.sum() >= planted.keep_12.sum()
    moved = np.linalg.norm(scans[2].mesh.vertices[v3[bad]] - scans[2].mesh.vertices[m13.v_2[bad]], axis=1)
    assert not loose.keep_13[bad[moved > 3.0]].any()


# --------------------------------------------------------------------------- inputs

def test_bad_inputs_name_the_argument(scans, fmaps):
    A, B = scans[0], scans[1]
    with pytest.raises(InputError, match="mask"):
        mt.sift_matches(A.images.texture, A.images.mask[:10], B.images.texture, B.images.mask)
    with pytest.raises(InputError, match="ratio"):
        mt.match_descriptors(np.zeros((3, 8)), np.zeros((3, 8)), ratio=1.5)
    with pytest.raises(InputError, match="pix"):
        mt.pixels_to_vertices(A.images, np.zeros((4, 3)), A.mesh.faces)
    with pytest.raises(InputError, match="faces"):
        mt.pixels_to_vertices(A.images, np.zeros((4, 2)), A.mesh.faces[:10])
    with pytest.raises(InputError, match="spec_2"):
        mt.reliable_matches(A.mesh, A.images, A.spec, B.mesh, B.images, A.spec, fmaps[0, 1])
    with pytest.raises(InputError, match="images_1"):
        mt.reliable_matches(A.mesh, A.images.__class__(**{**A.images.__dict__, "raster": None}), A.spec,
                            B.mesh, B.images, B.spec, fmaps[0, 1])
