"""Expression models: offsets from each subject's neutral scan, analysed about zero (the Basel
Face Model 2017 layout), built from a scans.csv with subject and expression columns."""

import h5py
import numpy as np
import pytest

from mmbuild.build import BuildConfig, build
from mmbuild.datasets.synth import EXPRESSION_NAMES, N_EXPRESSION, make_face
from mmbuild.errors import InputError
from mmbuild.io import save_mesh_obj
from mmbuild.io.scans import discover_scans
from mmbuild.model.export import load_model_npz, load_statismo, save_model_npz, save_statismo
from mmbuild.model.model import add_expression_model, build_model


def _grid(n):
    i = np.arange(n - 1)
    return np.array([[a, a + 1, a + n] for a in i if a + n < n * n], dtype=np.int64)


def test_expression_offsets_span_the_true_directions_and_gamma_zero_is_the_identity():
    rng = np.random.default_rng(0)
    n = 60
    base = rng.standard_normal((n, 3)) * 40
    ident_dirs = rng.standard_normal((3, n, 3))
    expr_dirs = np.linalg.qr(rng.standard_normal((3 * n, 2)))[0].T.reshape(2, n, 3)
    neutrals = base + np.tensordot(rng.standard_normal((6, 3)) * 4, ident_dirs, axes=1)
    shapes, neutral_of = list(neutrals), [-1] * 6
    for s in range(6):
        for _ in range(2):
            shapes.append(neutrals[s] + np.tensordot(rng.standard_normal(2) * 5, expr_dirs, axes=1))
            neutral_of.append(s)
    shapes = np.stack(shapes)
    faces = _grid(8)[:10]
    identity = build_model(shapes[:6], None, faces, gpa=None, n_components=3)
    model = add_expression_model(identity, shapes, np.array(neutral_of), n_components=2)
    assert model.has_expression and model.n_expression_components == 2
    np.testing.assert_array_equal(model.expression_mean, 0.0)
    E = model.expression_components.reshape(2, -1)
    # the recovered expression span is the true one (principal angles ~ 0)
    cos = np.linalg.svd(E @ expr_dirs.reshape(2, -1).T, compute_uv=False)
    np.testing.assert_allclose(cos, 1.0, atol=1e-6)
    a = np.array([0.5, -1.0, 0.2])
    np.testing.assert_allclose(model.instance(a, gamma=np.zeros(2))[0], identity.instance(a)[0], atol=1e-12)
    np.testing.assert_allclose(model.instance(a, gamma=[1.0])[0] - identity.instance(a)[0],
                               model.expression_std[0] * model.expression_components[0], atol=1e-12)
    with pytest.raises(InputError, match="gamma"):
        identity.instance(a, gamma=[1.0])
    with pytest.raises(InputError, match="neutral_of"):
        add_expression_model(identity, shapes, np.full(len(shapes), -1))


def test_expression_model_files_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    n = 40
    mean = rng.standard_normal((n, 3))
    comps = np.linalg.qr(rng.standard_normal((3 * n, 3)))[0].T.reshape(3, n, 3)
    from mmbuild.model.model import Model

    m = Model(mean_shape=mean, shape_components=comps[:2], shape_variances=np.array([4.0, 1.0]),
              faces=_grid(7)[:8], expression_mean=np.zeros((n, 3)), expression_components=comps[2:],
              expression_variances=np.array([2.0]), expression_noise_variance=0.01)
    back = load_model_npz(save_model_npz(tmp_path / "m.npz", m))
    np.testing.assert_array_equal(back.expression_components, m.expression_components)
    assert back.expression_noise_variance == 0.01
    save_statismo(tmp_path / "m.h5", m)
    with h5py.File(tmp_path / "m.h5", "r") as f:  # plain h5py: the BFM 2017 layout
        assert f["catalog/MorphableModel.expression/modelPath"][()].decode().strip("/") == "expression"
        basis = f["expression/model/pcaBasis"][()]
        assert basis.shape == (3 * n, 1)
        np.testing.assert_allclose(basis[:, 0], comps[2].reshape(-1), atol=1e-6)
        np.testing.assert_array_equal(f["expression/model/mean"][()], 0.0)
        np.testing.assert_allclose(f["expression/model/pcaVariance"][()], [2.0])
    h5 = load_statismo(tmp_path / "m.h5")
    assert h5.n_expression_components == 1
    np.testing.assert_allclose(h5.expression_components, m.expression_components, atol=1e-6)


def test_a_build_with_subjects_and_expressions_writes_an_expression_model(tmp_path):
    scans = tmp_path / "scans"
    scans.mkdir()
    rows = ["scan,subject,expression"]
    rng = np.random.default_rng(5)
    jaw = EXPRESSION_NAMES.index("jaw_open")
    smile = EXPRESSION_NAMES.index("smile")
    for s in range(4):
        identity = rng.standard_normal(10) * 0.8
        for label, e in (("neutral", None), ("jaw", jaw), ("smile", smile)):
            expr = None
            if e is not None:
                expr = np.zeros(N_EXPRESSION)
                expr[e] = 0.8 + 0.2 * rng.random()
            face = make_face(identity=identity, expression=expr, n_vertices=3000, seed=100 + s).mesh
            name = f"p{s}_{label}"
            save_mesh_obj(scans / f"{name}.obj", face.replace(name=name), landmarks=True)
            rows.append(f"{name}.obj,p{s},{label}")
    (scans / "scans.csv").write_text("\n".join(rows) + "\n")
    cfg = BuildConfig.from_dict({"uv.size": 128, "template.spacing": 2.0, "flow.rounds": 1})
    res = build(discover_scans(scans), tmp_path / "out", cfg)
    m = res.model
    assert m.has_expression and m.n_expression_components >= 2
    # the identity model is the neutral scans' (4 subjects: at most 3 components)
    assert m.n_shape_components <= 3
    # every registered expression offset lies (mostly) in the expression span
    back = load_statismo(tmp_path / "out" / "model.h5")
    assert back.n_expression_components == m.n_expression_components
    E = m.expression_components.reshape(m.n_expression_components, -1)
    names = res.names
    for s in range(4):
        n_i, j_i = names.index(f"p{s}_neutral"), names.index(f"p{s}_jaw")
        ok = res.present[n_i] & res.present[j_i]
        d = (res.shapes[j_i] - res.shapes[n_i])
        d[~ok] = 0.0
        d = d - d[ok].mean(0)  # the scans' placements differ by a small shift
        resid = d.reshape(-1) - E.T @ (E @ d.reshape(-1))
        assert np.linalg.norm(resid) < 0.5 * np.linalg.norm(d)
    np.testing.assert_allclose(m.instance(gamma=np.zeros(m.n_expression_components))[0], m.instance()[0])
    # `mmbuild evaluate` on it: texture consistency per subject (each subject's 3 scans share
    # one skin: small against the variance between different people's colours)
    from mmbuild.model.evaluate import evaluate_build, texture_consistency

    metrics = evaluate_build(tmp_path / "out", max_components=2, n_samples=20)
    tc = metrics.texture_consistency
    assert set(tc["subjects"]) == {"p0", "p1", "p2", "p3"}
    between = texture_consistency(res.colors, res.present, np.array([f"x{i % 4}" for i in range(len(names))]))
    assert tc["mean"] < 0.5 * np.mean([v for v, _ in between.values()])
