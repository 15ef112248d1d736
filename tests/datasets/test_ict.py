"""Real ICT-FaceKit identities (USC ICT, MIT licence), remeshed into scans, through the build.

The scans come from :mod:`ict` (mmbuild/datasets/ict.py): every scan is a fresh Poisson-disk remesh of
the ICT face with its own topology, so the ground truth (the neutral-mesh point of every scan
vertex, carried through the build as the attributes ``gt_x, gt_y, gt_z``) measures the
correspondence a build finds, in millimetres. Run with ``-s`` to see the numbers.
"""

import numpy as np
import pytest

from mmbuild.build import BuildConfig, build
from mmbuild.datasets import ict
from mmbuild.datasets.metrics import principal_angles

N_SCANS = 10
IDENTITY_SCALE = 1.5   # identity weights ~ N(0, 1.5^2): ~5 mm RMS between people (1.0: 3.3 mm)


@pytest.fixture(scope="module")
def data():
    from conftest import require_data

    return ict.load_ict(require_data("ict-facekit", "ict_facekit_light.npz"))


# ---------------------------------------------------------------------------------------
# the generator
# ---------------------------------------------------------------------------------------

def test_every_seed_gives_a_fresh_valid_mesh(data):
    from scipy.spatial import cKDTree

    from mmbuild.mesh import check_mesh, face_normals

    a, ta = ict.make_ict_scan(data, seed=1, n_vertices=8000, texture_size=64, pose=None, rings=0)
    b, tb = ict.make_ict_scan(data, seed=2, n_vertices=8000, texture_size=64, pose=None, rings=0)
    a2, _ = ict.make_ict_scan(data, seed=1, n_vertices=8000, texture_size=64, pose=None, rings=0)
    assert np.array_equal(a.vertices, a2.vertices) and np.array_equal(a.faces, a2.faces)  # deterministic
    for m in (a, b):
        assert abs(m.n_vertices - 8000) < 0.05 * 8000
        assert check_mesh(m).n_faces == m.n_faces  # no degenerate triangles
    assert a.n_vertices != b.n_vertices or not np.array_equal(a.faces, b.faces)
    # not the model's vertices: only the 68 landmarks are sampled at ICT vertices
    for m in (a, b):
        assert (cKDTree(data.neutral).query(m.vertices)[0] < 1e-6).sum() == 68
    # the vertex sets differ: few vertices of one scan are within 0.1 mm of the other's
    assert (cKDTree(b.vertices).query(a.vertices)[0] < 0.1).mean() < 0.05
    # counter-clockwise seen from outside: normals agree with the ICT surface's
    corners, _, _ = ict.project_to_reference(data, ta.neutral[a.faces].mean(1))
    ref_n = face_normals(data.neutral, corners)
    assert ((face_normals(a.vertices, a.faces) * ref_n).sum(1) > 0).mean() > 0.98


def test_landmarks_are_the_ict_landmarks_on_the_scan(data):
    from mmbuild.mesh import closest_points

    ident = ict.random_identity(3)
    m, t = ict.make_ict_scan(data, identity=ident, seed=4, n_vertices=8000, texture_size=64)
    c, _, _ = closest_points(m.vertices, m.faces, m.landmarks)
    assert np.abs(c - m.landmarks).max() < 1e-9
    lm_model = data.shape(ident, vertices=data.landmarks68)
    assert np.abs(t.to_model_frame(m.landmarks) - lm_model).max() < 1e-9
    assert not np.allclose(t.rotation, np.eye(3))  # pose="random" moved it


def test_ground_truth_maps_each_vertex_to_its_point_on_the_neutral_mesh(data):
    m, t = ict.make_ict_scan(data, seed=5, n_vertices=8000, texture_size=64, pose=None)
    assert np.array_equal(m.vertices, t.neutral)  # identity 0, no pose: the scan is the neutral
    posed, tp = ict.make_ict_scan(data, seed=5, n_vertices=8000, texture_size=64, pose="random")
    assert np.abs(tp.to_model_frame(posed.vertices) - t.neutral).max() < 1e-9
    # the points lie on the neutral surface (Phong tessellation of it: a fraction of a mm
    # off the flat triangles; the eye / mouth fill is flat)
    _, _, c = ict.project_to_reference(data, t.neutral)
    d = np.linalg.norm(c - t.neutral, axis=1)
    assert np.median(d) < 0.06 and d.max() < 0.5 and d[~t.on_surface].max() < 1e-9
    # another person: each vertex moves by the ICT identity displacement of its point
    ident = ict.random_identity(6, scale=IDENTITY_SCALE)
    s, ts = ict.make_ict_scan(data, identity=ident, seed=5, n_vertices=8000, texture_size=64, pose=None)
    assert np.array_equal(ts.neutral, t.neutral)
    delta = data.shape(ident) - data.neutral
    lin = np.einsum("nj,njc->nc", ts.bary, delta[ts.corners])
    err = np.linalg.norm((s.vertices - ts.neutral) - lin, axis=1)
    moved = np.linalg.norm(lin, axis=1)
    assert np.median(moved) > 2.0 and np.median(err) < 0.05 and err.max() < 0.5


def test_texture_colour_is_a_function_of_the_anatomical_point(data):
    from scipy.spatial import cKDTree

    from mmbuild.correspond.descriptors import vertex_texture

    a, ta = ict.make_ict_scan(data, identity=ict.random_identity(7, scale=IDENTITY_SCALE), seed=7,
                              n_vertices=10000, texture_size=512)
    b, tb = ict.make_ict_scan(data, identity=ict.random_identity(8, scale=IDENTITY_SCALE), seed=8,
                              n_vertices=10000, texture_size=512)
    ca, cb = vertex_texture(a), vertex_texture(b)
    err = np.abs(ca - ict.ict_colour(data, ta.neutral)).max(1)
    assert np.median(err) < 0.005 and np.percentile(err, 99) < 0.06  # bilinear texels vs exact
    # the same anatomical point (within 0.2 mm) has the same colour in both scans
    dist, j = cKDTree(tb.neutral).query(ta.neutral)
    pair = dist < 0.2
    assert pair.sum() > 100
    diff = np.abs(ca[pair] - cb[j[pair]]).max(1)
    assert np.median(diff) < 0.005 and np.percentile(diff, 90) < 0.02
    # and it is a face: lips pinker than the cheek, brows and pupils dark
    col = ict.ict_colour(data, data.neutral[data.landmarks68])
    lip, cheek, brow = col[51], col[1], col[19]
    assert lip[0] - lip[1] > cheek[0] - cheek[1] + 0.05
    assert brow.mean() < 0.6 * cheek.mean()
    assert ca.std(axis=0).min() > 0.03


def test_per_person_skin_shares_the_anatomy_not_the_detail(data):
    """``texture_seed`` paints each person's own skin: brows, lips and eyes stay on the same
    anatomy, the fine detail (pores, spots) of two people does not correlate."""
    from scipy import ndimage

    F = data.triangles[data.face_triangles]
    P = data.neutral
    # points on a cheek patch, on a fine 0.25 mm grid along the surface (x, y)
    c = (P[data.landmarks68[2]] + P[data.landmarks68[31]]) / 2
    g = np.stack(np.meshgrid(np.arange(-8, 8, 0.25), np.arange(-8, 8, 0.25)), -1).reshape(-1, 2)
    from mmbuild.mesh import closest_points

    pts = closest_points(P, F, np.column_stack([c[0] + g[:, 0], c[1] + g[:, 1], np.full(len(g), c[2] + 5.0)]))[0]

    def detail(variant):
        lum = ict.ict_colour(data, pts, variant=variant).mean(1).reshape(64, 64)
        return (lum - ndimage.gaussian_filter(lum, 6)).ravel()

    a, a2, b = detail(1), detail(1), detail(2)
    assert np.allclose(a, a2)  # deterministic
    assert abs(np.corrcoef(a, b)[0, 1]) < 0.3  # other people's skin detail does not match
    assert np.corrcoef(detail(None), detail(None))[0, 1] > 0.999
    lm = data.neutral[data.landmarks68]
    for v in (1, 2, 3):
        col = ict.ict_colour(data, lm, variant=v)
        assert col[19].mean() < 0.75 * col[1].mean()  # brows darker than the cheek


def test_landmark_noise_snapped_onto_the_surface(data):
    from mmbuild.mesh import closest_points

    clean, _ = ict.make_ict_scan(data, seed=11, n_vertices=8000, texture_size=64, pose=None)
    m, _ = ict.make_ict_scan(data, seed=11, n_vertices=8000, texture_size=64, pose=None,
                             landmark_noise_mm=2.0 / np.sqrt(2), landmark_snap=True)
    on = closest_points(m.vertices, m.faces, m.landmarks)[0]
    assert np.abs(on - m.landmarks).max() < 1e-6  # on the scan
    off = np.linalg.norm(m.landmarks - clean.landmarks, axis=1)
    assert 1.4 < np.sqrt((off ** 2).mean()) < 2.6  # 2 mm RMS


# ---------------------------------------------------------------------------------------
# the build
# ---------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def database(data):
    scans, truths = ict.make_ict_database(data, N_SCANS, seed=1, identity_scale=IDENTITY_SCALE,
                                          n_vertices=12000, texture_size=512)
    return scans, truths


@pytest.fixture(scope="module")
def builds(database, tmp_path_factory, gl_rasteriser):
    scans, truths = database
    out = {}
    for flow in (False, True):
        cfg = BuildConfig.from_dict({"uv.size": 512, "template.spacing": 2.0, "flow.enabled": flow})
        folder = tmp_path_factory.mktemp(f"ict_flow{flow}")
        out[flow] = build(scans, folder, cfg, attributes=[t.attributes() for t in truths],
                          rasteriser=gl_rasteriser)
    return out


def _landmark_error(data, res):
    """(N, 68) distance (mm) of the neutral point each template landmark landed on to the
    ICT landmark (the scans' landmarks are exactly those points)."""
    pts, _ = ict.ground_truth_points(res)
    return np.linalg.norm(pts[:, res.template.landmark_indices] - data.neutral[data.landmarks68], axis=2)


def test_correspondence_error_of_tps_and_flow(builds, data):
    """Measured (10 scans, 512 px, database seeds 1-3): TPS-only mean 1.51-1.65 mm (p95
    2.9-3.3), TPS+flow 2.88-3.13 mm; at 1024 px the same (examples/bench_ict.py). TPS alone
    is exact at the 68 landmarks and interpolates smoothly between them, so its error is the
    part of the ~5 mm RMS identity variation the landmarks do not pin down. The bounds
    leave ~20 % for other draws; the flow bound only guards against it getting worse still
    (see test_flow_improves_on_tps)."""
    tps, flow = ict.correspondence_error(builds[False]), ict.correspondence_error(builds[True])
    lt, lf = _landmark_error(data, builds[False]), _landmark_error(data, builds[True])
    print(f"\nICT correspondence error, {N_SCANS} scans (identity x{IDENTITY_SCALE}): "
          f"TPS mean {tps.mean:.2f} / median {tps.median:.2f} / p95 {tps.p95:.2f} mm; "
          f"TPS+flow mean {flow.mean:.2f} / median {flow.median:.2f} / p95 {flow.p95:.2f} mm; "
          f"template landmarks off the scan landmarks (median): TPS {np.median(lt):.2f} mm, "
          f"TPS+flow {np.median(lf):.2f} mm")
    assert tps.mean < 2.0 and tps.p95 < 4.0
    assert flow.mean < 3.75
    assert np.median(lt) < 0.25  # the TPS interpolates the landmarks


def test_flow_improves_on_tps(builds):
    """Landmark-anchored flow on texture + curvature (without the anchors, curvature flow alone
    drifted ~2 mm off the landmarks on these identities and doubled the TPS error)."""
    assert ict.correspondence_error(builds[True]).mean < ict.correspondence_error(builds[False]).mean


@pytest.mark.parametrize("flow", [False, True], ids=["tps", "tps+flow"])
def test_learned_shape_space_spans_the_ict_identity_space(builds, data, database, flow):
    """Principal angles between the learned shape subspace and the ICT identity subspace
    (100 directions + the 7 similarity motions of the mean). Measured over database seeds
    1-3, first three angles: TPS 7.7-9.8 / 9.3-10.4 / 11.5-12.6 deg, TPS+flow 10.1-11.2 /
    10.9-13.6 / 13.8-15.4 deg."""
    res = builds[flow]
    m = res.model
    k = m.shape_components.shape[0]
    assert k >= 5
    learned = ict.learned_basis(m)
    ang = np.degrees(principal_angles(learned, ict.true_identity_basis(data, res, m)))
    weights = np.stack([t.identity for t in database[1]])
    own = np.degrees(principal_angles(learned, ict.true_identity_basis(data, res, m, weights=weights)))
    print(f"\nprincipal angles ({'TPS+flow' if flow else 'TPS'}), learned vs ICT identity space (deg): "
          f"{np.round(ang, 1)}; vs the span of these {len(weights)} people: {np.round(own, 1)}")
    assert ang[0] < 15 and ang[:3].max() < 20


def test_scans_with_open_eyes_and_mouth_build(data, tmp_path, gl_rasteriser):
    scans, truths = ict.make_ict_database(data, 3, seed=2, n_vertices=6000, texture_size=256,
                                          fill_holes=False)
    res = build(scans, tmp_path, BuildConfig.from_dict({"uv.size": 512, "template.spacing": 4.0, "flow.enabled": False}),
                attributes=[t.attributes() for t in truths], rasteriser=gl_rasteriser)
    assert res.names == [s.name for s in scans] and not res.failed
