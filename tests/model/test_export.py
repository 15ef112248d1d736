"""Tests of mmbuild.model.export: statismo / BFM HDF5, npz and PLY writers.

The HDF5 layout is checked with plain h5py, independently of the loader.
"""

import json
import os

import h5py
import numpy as np
import pytest
import trimesh

from meshes import grid_faces
from mmbuild.errors import InputError
from mmbuild.model.export import load_model_npz, load_statismo, save_component_meshes, save_model_npz, save_statismo
from mmbuild.model.model import Model, build_model


def _grid(nx=12, ny=9):
    x, y = np.meshgrid(np.linspace(-50, 50, nx), np.linspace(-60, 60, ny))
    z = 25 * np.exp(-(x ** 2 + y ** 2) / 2000.0)
    verts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    return verts, grid_faces(nx, ny)


@pytest.fixture(scope="module")
def model():
    verts, faces = _grid()
    n = verts.shape[0]
    rng = np.random.default_rng(0)
    N = 12
    S, _ = np.linalg.qr(rng.standard_normal((3 * n, 4)))
    C, _ = np.linalg.qr(rng.standard_normal((3 * n, 3)))
    shapes = verts + (rng.standard_normal((N, 4)) * [5.0, 3.0, 2.0, 1.0] @ S.T).reshape(N, n, 3)
    colors = np.clip(0.5 + (rng.standard_normal((N, 3)) * [0.1, 0.05, 0.02] @ C.T).reshape(N, n, 3), 0, 1)
    return build_model(shapes, colors, faces, variance_fraction=0.999,
                       landmark_indices=np.array([3, 50, 100]))


def _text(ds):
    value = ds[()]
    assert isinstance(value, bytes)
    return value.decode()


def test_statismo_layout_read_with_plain_h5py(tmp_path, model):
    path = save_statismo(tmp_path / "model.h5", model, metadata={"dataset": "synthetic grid"})
    n, m = model.n_vertices, model.faces.shape[0]
    ks, kc = model.n_shape_components, model.n_color_components
    with h5py.File(path, "r") as f:
        for group in (f, f["shape"], f["color"]):
            assert group["version/majorVersion"].dtype == np.int32
            assert group["version/majorVersion"].shape == ()
            assert int(group["version/majorVersion"][()]) == 0
            assert int(group["version/minorVersion"][()]) == 9
        assert _text(f["catalog/MorphableModel/modelPath"]) == "/"
        assert _text(f["catalog/MorphableModel.shape/modelPath"]) == "/shape"
        assert _text(f["catalog/MorphableModel.shape/modelType"]) == "POLYGON_MESH_MODEL"
        assert _text(f["catalog/MorphableModel.color/modelPath"]) == "/color"
        assert _text(f["catalog/MorphableModel.color/modelType"]) == "POLYGON_MESH_DATA_MODEL"
        for part, k, mean, comps, var, noise in (
                ("shape", ks, model.mean_shape, model.shape_components, model.shape_variances,
                 model.shape_noise_variance),
                ("color", kc, model.mean_color, model.color_components, model.color_variances,
                 model.color_noise_variance)):
            g = f[part]
            ds = {name: g[f"model/{name}"] for name in ("mean", "pcaBasis", "pcaVariance", "noiseVariance")}
            assert ds["mean"].shape == (3 * n,) and ds["mean"].dtype == np.float32
            assert ds["pcaBasis"].shape == (3 * n, k) and ds["pcaBasis"].dtype == np.float32
            assert ds["pcaVariance"].shape == (k,) and ds["pcaVariance"].dtype == np.float32
            assert ds["noiseVariance"].shape == () and ds["noiseVariance"].dtype == np.float32
            # mean xyz interleaved, equal to the model to float32 precision
            assert np.array_equal(ds["mean"][()], mean.astype(np.float32).ravel())
            assert np.array_equal(ds["pcaVariance"][()], var.astype(np.float32))
            assert ds["noiseVariance"][()] == np.float32(noise)
            B = ds["pcaBasis"][()].astype(np.float64)
            assert np.abs(B.T @ B - np.eye(k)).max() < 1e-5  # orthonormal columns
            assert np.array_equal(B[:, 0], comps[0].ravel().astype(np.float32))
            rep = g["representer"]
            assert rep.attrs["datasetType"] == b"POLYGON_MESH"
            assert rep["points"].shape == (3, n) and rep["points"].dtype == np.float32
            assert np.array_equal(rep["points"][()], model.mean_shape.T.astype(np.float32))
            assert rep["cells"].shape == (3, m) and rep["cells"].dtype == np.int32
            assert np.array_equal(rep["cells"][()], model.faces.T)
            info = g["modelinfo"]
            assert "build-time" in info and info["scores"].shape == (1, 1)
            assert _text(info["modelBuilder-0/builderName"]) == "mmbuild.model.model.build_model"
            assert _text(info["modelBuilder-0/dataInfo/dataset"]) == "synthetic grid"
            assert "parameters" in info["modelBuilder-0"]
        assert f["shape/representer"].attrs["name"] == b"gravis::MeshShapeRepresenter"
        assert f["color/representer"].attrs["name"] == b"gravis::MeshColorRepresenter"
        assert _text(f["color/representer/colorspace"]) == "RGB"
        colour_mean = f["color/model/mean"][()]
        assert colour_mean.min() >= 0.0 and colour_mean.max() <= 1.0  # BFM: RGB in [0, 1]
        assert "expression" not in f
        landmarks = json.loads(_text(f["metadata/landmarks/json"]))
        assert [lm["coordinates"] for lm in landmarks] == \
            model.mean_shape[[3, 50, 100]].tolist()
        assert np.array_equal(f["metadata/mmbuild/landmark_indices"][()], [3, 50, 100])
        # statismo strings are null-terminated fixed-length strings
        tid = f["shape/modelinfo/build-time"].id.get_type()
        assert tid.get_strpad() == h5py.h5t.STR_NULLTERM


def test_statismo_round_trip(tmp_path, model):
    path = save_statismo(tmp_path / "model.h5", model)
    back = load_statismo(path)
    for name in ("mean_shape", "shape_components", "shape_variances", "mean_color",
                 "color_components", "color_variances"):
        a, b = getattr(model, name), getattr(back, name)
        assert b.shape == a.shape
        assert np.array_equal(b, a.astype(np.float32).astype(np.float64)), name
    assert back.shape_noise_variance == float(np.float32(model.shape_noise_variance))
    assert np.array_equal(back.faces, model.faces) and back.faces.dtype == np.int64
    assert np.array_equal(back.landmark_indices, model.landmark_indices)
    assert back.alignment == model.alignment
    alpha = np.arange(model.n_shape_components) * 0.5 - 1
    v, c = model.instance(alpha, [1.0])
    v2, c2 = back.instance(alpha, [1.0])
    assert np.abs(v2 - v).max() < 1e-4 * np.abs(v).max()
    assert np.abs(c2 - c).max() < 1e-6


def test_statismo_shape_only_model(tmp_path, model):
    shape_only = Model(mean_shape=model.mean_shape, shape_components=model.shape_components,
                       shape_variances=model.shape_variances, faces=model.faces, alignment="rigid")
    path = save_statismo(tmp_path / "shape.h5", shape_only)
    with h5py.File(path, "r") as f:
        assert "color" not in f and "MorphableModel.color" not in f["catalog"]
    back = load_statismo(path)
    assert not back.has_color and back.alignment == "rigid" and back.landmark_indices is None


def test_load_plain_statismo_08_shape_model(tmp_path, model):
    # A single statismo model at the root in the 0.8 format (basis stored as U * sqrt(var)).
    n, k = model.n_vertices, model.n_shape_components
    U = model.shape_components.reshape(k, -1).T
    path = tmp_path / "legacy.h5"
    with h5py.File(path, "w") as f:
        f["version/majorVersion"] = np.int32(0)
        f["version/minorVersion"] = np.int32(8)
        f["model/mean"] = model.mean_shape.ravel().astype(np.float32)
        f["model/pcaBasis"] = (U * np.sqrt(model.shape_variances)).astype(np.float32)
        f["model/pcaVariance"] = model.shape_variances.astype(np.float32)
        f["model/noiseVariance"] = np.float32(0.0)
        f["representer/points"] = model.mean_shape.T.astype(np.float32)
        f["representer/cells"] = model.faces.T.astype(np.uint32)
    back = load_statismo(path)
    assert back.n_vertices == n and back.n_shape_components == k and not back.has_color
    B = back.shape_components.reshape(k, -1)
    assert np.abs(B @ B.T - np.eye(k)).max() < 1e-5


def test_load_statismo_errors_name_the_file(tmp_path, model):
    path = save_statismo(tmp_path / "model.h5", model)
    with h5py.File(path, "r+") as f:
        del f["shape/version/minorVersion"]
        f["shape/version/minorVersion"] = np.int32(7)
    with pytest.raises(InputError, match=r"model\.h5.*version 0\.7"):
        load_statismo(path)

    broken = save_statismo(tmp_path / "broken.h5", model)
    with h5py.File(broken, "r+") as f:
        del f["shape/model/pcaBasis"]
    with pytest.raises(InputError, match=r"broken\.h5.*missing /shape/model/pcaBasis"):
        load_statismo(broken)

    empty = tmp_path / "empty.h5"
    h5py.File(empty, "w").close()
    with pytest.raises(InputError, match=r"empty\.h5.*no statismo model"):
        load_statismo(empty)
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5")
    with pytest.raises(InputError, match=r"notes\.h5.*HDF5"):
        load_statismo(text)
    with pytest.raises(InputError, match="no such file"):
        load_statismo(tmp_path / "absent.h5")


def test_npz_round_trip(tmp_path, model):
    back = load_model_npz(save_model_npz(tmp_path / "model.npz", model))
    for name in ("mean_shape", "shape_components", "shape_variances", "mean_color",
                 "color_components", "color_variances", "faces", "landmark_indices"):
        assert np.array_equal(getattr(back, name), getattr(model, name)), name
    assert back.shape_noise_variance == model.shape_noise_variance
    assert back.color_noise_variance == model.color_noise_variance
    assert back.alignment == model.alignment
    shape_only = Model(mean_shape=model.mean_shape, shape_components=model.shape_components[:2],
                       shape_variances=model.shape_variances[:2], faces=model.faces)
    back = load_model_npz(save_model_npz(tmp_path / "shape_only.npz", shape_only))
    assert not back.has_color and back.landmark_indices is None and back.n_shape_components == 2
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(InputError, match=r"other\.npz.*not an mmbuild model"):
        load_model_npz(tmp_path / "other.npz")


def test_component_meshes_parse_with_trimesh(tmp_path, model):
    folder = tmp_path / "pcs"
    files = save_component_meshes(folder, model, n_components=2, sigma=3.0)
    names = [p.name for p in files]
    assert names == ["mean.ply",
                     "shape_pc1_plus3sd.ply", "shape_pc1_minus3sd.ply",
                     "shape_pc2_plus3sd.ply", "shape_pc2_minus3sd.ply",
                     "color_pc1_plus3sd.ply", "color_pc1_minus3sd.ply",
                     "color_pc2_plus3sd.ply", "color_pc2_minus3sd.ply"]
    assert sorted(os.listdir(folder)) == sorted(names)  # no temporary files left
    for p in files:
        mesh = trimesh.load(p, process=False)
        assert len(mesh.vertices) == model.n_vertices
        assert np.array_equal(mesh.faces, model.faces)
        assert mesh.visual.vertex_colors.shape == (model.n_vertices, 4)
    mean = trimesh.load(folder / "mean.ply", process=False)
    assert np.array_equal(mean.vertices, model.mean_shape)  # stored as doubles (io.save_mesh_ply)
    expected = np.rint(np.clip(model.mean_color, 0, 1) * 255).astype(np.uint8)
    assert np.array_equal(mean.visual.vertex_colors[:, :3], expected)
    plus = trimesh.load(folder / "shape_pc1_plus3sd.ply", process=False)
    v, _ = model.instance([3.0])
    assert np.array_equal(plus.vertices, v)


def test_failed_writes_leave_no_partial_file(tmp_path, model):
    missing = tmp_path / "no" / "such" / "folder"
    for save, name in ((save_statismo, "m.h5"), (save_model_npz, "m.npz")):
        with pytest.raises(InputError, match="does not exist"):
            save(missing / name, model)
    assert not (tmp_path / "no").exists()

    # The target is a directory: the file is written completely, the final rename fails,
    # and the temporary file is removed.
    out = tmp_path / "out"
    out.mkdir()
    for save, name in ((save_statismo, "m.h5"), (save_model_npz, "m.npz")):
        (out / name).mkdir()
        with pytest.raises(InputError, match=name.replace(".", r"\.")):
            save(out / name, model)
    assert sorted(os.listdir(out)) == ["m.h5", "m.npz"]  # just the two directories

    # An existing good file survives a failed overwrite.
    good = save_statismo(tmp_path / "good.h5", model)
    before = good.read_bytes()
    with pytest.raises(InputError, match="metadata"):
        save_statismo(good, model, metadata={"a/b": "x"})
    assert good.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.h5", "out"]
