"""End to end: synthetic faces with ground truth -> model, cache behaviour, bad scans, HDF5."""

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from mmbuild.build import BuildConfig, build
from mmbuild.datasets import synth
from mmbuild.datasets.metrics import similarity_directions, synth_correspondence_error
from mmbuild.io.scans import discover_scans


def gt_error(res):
    return synth_correspondence_error(res.extras, res.present)


@pytest.fixture(scope="module")
def database():
    faces = synth.make_database(10, seed=11, n_vertices=12000, pose="random", atlas="shuffled")
    scans = [f.mesh.replace(name=f"face_{i:02d}") for i, f in enumerate(faces)]
    truth = [{"gt_s": f.st[:, 0], "gt_t": f.st[:, 1]} for f in faces]
    return faces, scans, truth


@pytest.fixture(scope="module")
def builds(database, tmp_path_factory, gl_rasteriser):
    _, scans, truth = database
    out = {}
    for flow in (False, True):
        cfg = BuildConfig.from_dict({"uv.size": 512, "template.spacing": 2.0, "flow.enabled": flow})
        folder = tmp_path_factory.mktemp(f"flow{flow}")
        out[flow] = (build(scans, folder, cfg, attributes=truth, rasteriser=gl_rasteriser), folder)
    return out


def test_correspondence_error_below_1mm_and_flow_helps(builds):
    tps, flow = gt_error(builds[False][0]), gt_error(builds[True][0])
    print(f"\ncorrespondence error, 10 synthetic faces: TPS mean {tps.mean:.3f} / p95 {tps.p95:.3f} mm; "
          f"TPS+flow mean {flow.mean:.3f} / p95 {flow.p95:.3f} mm")
    assert tps.mean < 1.2
    assert flow.mean < 1.0
    assert flow.mean < tps.mean


def test_evaluate_a_built_model(builds, tmp_path, capsys):
    """`mmbuild evaluate` on a build writes metrics.json whose curves behave as metrics must."""
    from mmbuild.cli import main

    assert main(["evaluate", str(builds[True][1]), "-o", str(tmp_path), "--samples", "50"]) == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["n_scans"] == 10 and m["shape"]["k"] == list(range(1, 9)) and "color" in m
    c, g = np.array(m["shape"]["compactness"]), np.array(m["shape"]["generalisation_mm"])
    assert np.all(np.diff(c) > 0) and c[-1] <= 1 and np.all(np.diff(g) < 0) and g[0] > 0
    assert np.all(np.array(m["shape"]["specificity_mm"]) > 0)
    assert "compactness" in capsys.readouterr().out
    # the plots: a real PNG, three panels per part (shape, colour)
    from mmbuild.io import load_image

    png = load_image(tmp_path / "metrics.png")
    assert png.shape[0] > 400 and png.shape[1] > 800 and png[..., :3].std() > 0.05


def test_registered_meshes_lie_on_their_scans_in_the_scan_frame(builds, database):
    from mmbuild.io import load_mesh
    from mmbuild.mesh import closest_points

    res, folder = builds[True]
    _, scans, _ = database
    for j in (0, 7):
        reg = load_mesh(folder / "correspondence" / f"{scans[j].name}.ply", landmarks=False)
        assert reg.n_vertices == res.template.n_vertices
        assert np.array_equal(reg.faces, res.template.faces)
        i = res.names.index(scans[j].name)
        v = reg.vertices[res.present[i]]
        c, _, _ = closest_points(scans[j].vertices, scans[j].faces, v)
        d = np.linalg.norm(c - v, axis=1)
        assert np.percentile(d, 99) < 0.1, np.percentile(d, 99)  # on the surface (mm)
        # template landmarks land on the scan's landmarks
        lm = reg.vertices[res.template.landmark_indices]
        assert np.median(np.linalg.norm(lm - scans[j].landmarks, axis=1)) < 0.5


def test_model_file_read_with_plain_h5py(builds):
    res, folder = builds[True]
    m = res.model
    with h5py.File(folder / "model.h5", "r") as f:
        mean = f["shape/model/mean"][()]
        basis = f["shape/model/pcaBasis"][()]
        assert mean.dtype == np.float32 and mean.shape == (3 * res.template.n_vertices,)
        assert basis.shape == (3 * res.template.n_vertices, m.shape_components.shape[0])
        assert np.allclose(basis.T @ basis, np.eye(basis.shape[1]), atol=1e-4)
        assert f["shape/representer/cells"].shape == (3, len(res.template.faces))
        for part in ("shape", "color"):
            assert int(f[f"{part}/version/majorVersion"][()]) == 0
            assert int(f[f"{part}/version/minorVersion"][()]) == 9
            assert f"{part}/modelinfo" in f
        assert f["catalog/MorphableModel.shape/modelPath"][()].decode().strip("/") == "shape"
        assert np.allclose(mean.reshape(-1, 3), m.mean_shape, atol=1e-3)
        assert "color" in f and f["color/model/mean"].shape == mean.shape
    assert (folder / "model.npz").exists() and (folder / "model_meshes" / "mean.ply").exists()
    cfg = (folder / "build.toml").read_text()
    assert "[template]\nspacing = 2.0" in cfg and "[flow]\nenabled = true" in cfg


def true_identity_basis(res, model):
    """Columns: the synthetic identity directions at the template's anatomical points, plus the
    similarity motions of the mean shape (removed by Procrustes)."""
    st = np.stack([res.extras["gt_s"], res.extras["gt_t"]], axis=-1)
    st_ref = np.nanmean(np.where(res.present[..., None], st, np.nan), axis=0)
    base = synth.evaluate(st_ref)
    cols = []
    for k in range(synth.N_IDENTITY):
        e = np.zeros(synth.N_IDENTITY)
        e[k] = 1.0
        cols.append((synth.evaluate(st_ref, identity=e) - base).ravel())
    B = np.column_stack(cols + [similarity_directions(model.mean_shape)])
    return B[:, np.linalg.norm(B, axis=0) > 1e-9]  # the colour-only identity components have no shape


def test_learned_shape_space_spans_the_identity_variation(builds):
    """Principal angles between the learned shape subspace and the true identity subspace."""
    from mmbuild.datasets.metrics import principal_angles

    res, _ = builds[True]
    m = res.model
    k = m.shape_components.shape[0]
    assert k >= 5 and np.all(np.diff(m.shape_variances) <= 1e-9)
    learned = m.shape_components.reshape(k, -1).T
    ang = np.degrees(principal_angles(learned, true_identity_basis(res, m)))
    print(f"\nprincipal angles learned vs true identity subspace (deg): {np.round(ang, 1)}")
    # the leading components lie in the true subspace
    assert ang[0] < 12 and ang[:3].max() < 20 and np.median(ang) < 35


def _write_scans(folder, n, seed):
    from mmbuild.datasets.folders import write_synthetic

    return write_synthetic(folder, n=n, n_vertices=6000, seed=seed, quiet=True)


def test_rerun_resumes_and_bad_scans_are_skipped(tmp_path, gl_rasteriser):
    scans_dir = tmp_path / "scans"
    _write_scans(scans_dir, 4, seed=5)
    (scans_dir / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 9\n")
    out = tmp_path / "out"
    cfg = BuildConfig.from_dict({"uv.size": 256, "template.spacing": 2.0, "flow.rounds": 1})
    first = build(discover_scans(scans_dir), out, cfg, rasteriser=gl_rasteriser)
    assert sorted(first.recomputed) == [f"face_{i:03d}" for i in range(4)]
    failed = json.loads((out / "failed.json").read_text())
    assert len(failed) == 1 and failed[0]["scan"].endswith("broken.obj")
    assert "broken.obj" in failed[0]["error"] and "vertex" in failed[0]["error"]
    assert (out / "model.h5").exists()

    maps = sorted((out / "cache").glob("*/map-*.npy"))
    stamps = {p: p.stat().st_mtime_ns for p in maps}
    second = build(discover_scans(scans_dir), out, cfg, rasteriser=gl_rasteriser)
    assert second.recomputed == []
    assert {p: p.stat().st_mtime_ns for p in maps} == stamps  # no alignment redone either
    assert np.allclose(second.model.mean_shape, first.model.mean_shape)

    import shutil

    shutil.rmtree(out / "cache" / "face_002")
    third = build(discover_scans(scans_dir), out, cfg, rasteriser=gl_rasteriser)
    assert third.recomputed == ["face_002"]
    assert np.allclose(third.model.mean_shape, first.model.mean_shape, atol=1e-5)
    assert not list(out.rglob("*.tmp*"))


def test_fit_model_to_a_new_scan(builds, gl_rasteriser):
    from mmbuild.mesh import closest_points
    from mmbuild.model.fit import fit_scan, load_reference

    res, folder = builds[True]
    ref = load_reference(folder)
    rng = np.random.default_rng(99)
    new = synth.make_face(identity=rng.standard_normal(synth.N_IDENTITY), n_vertices=15000,
                          pose="random", seed=99, atlas="shuffled").mesh
    fit = fit_scan(res.model, ref, new, rasteriser=gl_rasteriser)
    assert fit.present.mean() > 0.95
    # the fitted instance lies close to the new scan's surface (in the scan's frame)
    c, _, _ = closest_points(new.vertices, new.faces, fit.vertices[fit.present])
    d = np.linalg.norm(c - fit.vertices[fit.present], axis=1)
    print(f"\nfit to a held-out face: rms to registration {fit.rms:.2f} mm, "
          f"median surface distance {np.median(d):.2f} mm")
    assert fit.rms < 2.5 and np.median(d) < 1.5
    # the mean face is fitted with small coefficients, a far face with larger ones
    mean_fit = fit_scan(res.model, ref, synth.make_face(n_vertices=15000, pose="random", seed=5).mesh,
                        rasteriser=gl_rasteriser)
    assert np.linalg.norm(mean_fit.alpha) < np.linalg.norm(fit.alpha) + 1.0
    # a scan that covers a small part of the template (the chin only) is refused, not "fitted"
    from mmbuild.errors import InputError

    keep = new.vertices[:, 1] < np.quantile(new.vertices[:, 1], 0.12)
    faces = new.faces[keep[new.faces].all(1)]
    used, inv = np.unique(faces, return_inverse=True)
    chin = new.replace(vertices=new.vertices[used], faces=inv.reshape(-1, 3), uv=None, faces_uv=None,
                       texture=None, vertex_colors=np.full((len(used), 3), 0.5), landmarks=new.landmarks)
    with pytest.raises(InputError, match="covers only"):
        fit_scan(res.model, ref, chin, rasteriser=gl_rasteriser)


def test_fit_cli_robust_icp_beats_the_uv_fit(builds, tmp_path, gl_rasteriser, capsys):
    """`mmbuild fit`: robust ICP under the prior on held-out scans, the fit report, refusals."""
    from mmbuild.cli import main
    from mmbuild.io import load_mesh, save_landmarks, save_mesh_obj
    from mmbuild.mesh import closest_points
    from mmbuild.model.fit import fit_scan, load_reference
    from mmbuild.model.icp import fit_surface

    res, folder = builds[True]
    rng = np.random.default_rng(7)
    face = synth.make_face(identity=rng.standard_normal(synth.N_IDENTITY), n_vertices=15000, pose="random",
                           seed=7, atlas="shuffled", noise_mm=0.1)
    scans = tmp_path / "scans"
    scans.mkdir()
    save_mesh_obj(scans / "held_out.obj", face.mesh)
    save_landmarks(scans / "held_out.ljson", face.mesh.landmarks)
    big = face.mesh.transformed(scale=10.0)  # centimetres read as millimetres the other way round
    save_mesh_obj(scans / "ten_times.obj", big)
    save_landmarks(scans / "ten_times.ljson", big.landmarks)
    out = tmp_path / "fits"
    code = main(["fit", str(folder), str(scans / "held_out.obj"), str(scans / "ten_times.obj"), "-o", str(out),
                 "--units", "mm"])
    assert code == 1  # one refused
    fit = json.loads((out / "held_out.fit.json").read_text())
    failed = json.loads((out / "failed.json").read_text())
    assert [Path(f["scan"]).name for f in failed] == ["ten_times.obj"]
    page = (out / "index.html").read_text()
    assert "held_out" in page and "ten_times" in page and (out / "renders" / "held_out.fit.png").is_file()
    assert fit["coverage"] > 0.9 and fit["landmark_rms_mm"] < 3.0
    # the ICP fit lies on the scan; the UV (TPS) fit of the same model lies further off
    mesh = load_mesh(scans / "held_out.obj")
    icp = fit_surface(res.model, mesh.replace(landmarks=face.mesh.landmarks))
    uv = fit_scan(res.model, load_reference(folder), face.mesh, rasteriser=gl_rasteriser)
    d_icp = np.linalg.norm(closest_points(mesh.vertices, mesh.faces, icp.vertices)[0] - icp.vertices, axis=1)
    d_uv = np.linalg.norm(closest_points(mesh.vertices, mesh.faces, uv.vertices)[0] - uv.vertices, axis=1)
    assert np.median(d_icp) < np.median(d_uv)
    assert abs(fit["rms_mm"] - icp.rms) < 0.05
    assert "rms" in capsys.readouterr().out
    print(f"\nheld-out synthetic face, median distance of the fit to the scan: ICP {np.median(d_icp):.2f} mm, "
          f"UV {np.median(d_uv):.2f} mm; CLI rms {fit['rms_mm']:.2f} mm")


def test_user_template_mesh_gives_the_model_its_topology(tmp_path, gl_rasteriser):
    from mmbuild.io import save_mesh_obj

    tmpl = synth.make_face(n_vertices=3000, seed=4).mesh.replace(name="template")
    save_mesh_obj(tmp_path / "template.obj", tmpl)  # writes the .ljson landmark sidecar too
    faces = synth.make_database(4, seed=8, n_vertices=8000, pose="random")
    truth = [{"gt_s": f.st[:, 0], "gt_t": f.st[:, 1]} for f in faces]
    cfg = BuildConfig.from_dict({"uv.size": 256, "template.mesh": str(tmp_path / "template.obj"), "flow.rounds": 1})
    res = build([f.mesh.replace(name=f"f{i}") for i, f in enumerate(faces)], tmp_path / "out", cfg,
                attributes=truth, rasteriser=gl_rasteriser)
    ids = np.load(tmp_path / "out" / "template.npz")["source_index"]
    assert res.template.n_vertices == len(ids) and len(ids) > 0.9 * tmpl.n_vertices
    # the model's landmarks are the template's landmark vertices
    lm_model = res.model.mean_shape[res.model.landmark_indices]
    assert lm_model.shape == (68, 3)
    err = gt_error(res)
    print(f"\nuser template ({tmpl.n_vertices} vertices): correspondence error mean {err.mean:.2f} mm")
    assert err.mean < 1.5


STAGES = ("correspond", "unwrap", "align", "template", "resample", "model")


def test_kill_9_at_each_stage_then_resume_gives_the_uninterrupted_model(tmp_path):
    """A build killed with SIGKILL as it enters each stage, then run again, ends with the model
    of an uninterrupted build (and no temporary file left behind). The kill comes when the
    stage announces itself in the log: wherever the process is by then, the resumed build must
    be the same, so the test does not depend on timing."""
    import signal
    import subprocess
    import sys

    from mmbuild.datasets.synth.faces import make_face
    from mmbuild.io import save_mesh_obj

    scans = tmp_path / "scans"
    scans.mkdir()
    rng = np.random.default_rng(8)
    for i in range(4):
        face = make_face(identity=rng.standard_normal(10) if i else None, n_vertices=2500, pose="random",
                         seed=80 + i).mesh.replace(name=f"s{i}")
        save_mesh_obj(scans / f"s{i}.obj", face, landmarks=i < 3)  # s3 gets landmarks from functional maps
    config = tmp_path / "build.toml"
    config.write_text("[uv]\nsize = 128\n[template]\nspacing = 2.0\n[flow]\nrounds = 1\n")
    cmd = [sys.executable, "-m", "mmbuild", "-v", "build", str(scans), "--config", str(config), "--workers", "1", "-q",
           "-o"]

    def model(out):
        with np.load(out / "model.npz", allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    ref_out = tmp_path / "uninterrupted"
    subprocess.run(cmd + [str(ref_out)], check=True, capture_output=True)
    ref = model(ref_out)
    for stage in STAGES:
        out = tmp_path / f"killed_at_{stage}"
        proc = subprocess.Popen(cmd + [str(out)], stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
        for line in proc.stderr:
            if f"stage {stage}" in line:
                proc.send_signal(signal.SIGKILL)
                break
        proc.stderr.close()
        assert proc.wait() == -signal.SIGKILL, f"the build ended before stage {stage}"
        assert not (out / "model.npz").exists() or stage == "model"
        done = subprocess.run(cmd + [str(out)], capture_output=True, text=True)
        assert done.returncode == 0, done.stderr
        got = model(out)
        assert got.keys() == ref.keys()
        for k in ref:
            np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{k} after a kill at {stage}")
        assert not list(out.rglob(".*.tmp*"))


def test_eos_export_loads_in_eos_and_fits_projected_landmarks(builds, tmp_path):
    """`mmbuild export --format eos`: eos-py loads the model, and fit_shape_and_pose on the 2D
    projections of a model instance's template landmarks returns a mesh and recovers the
    instance's coefficients."""
    eos = pytest.importorskip("eos")
    from mmbuild.cli import main
    from mmbuild.model.export import load_statismo

    _, folder = builds[True]
    assert main(["export", str(folder), "--format", "eos", "-o", str(tmp_path), "-q"]) == 0
    model = load_statismo(folder / "model.h5")
    back = eos.morphablemodel.load_model(str(tmp_path / "model.bin"))
    np.testing.assert_allclose(back.get_shape_model().get_mean(), model.mean_shape.ravel(), atol=1e-4)
    assert back.get_shape_model().get_num_principal_components() == model.n_shape_components
    assert len(back.get_landmark_definitions()) == 68 and len(back.get_texture_coordinates()) == model.n_vertices
    mapper = eos.core.LandmarkMapper(str(tmp_path / "ibug_to_mmbuild.txt"))
    lm = model.landmark_indices
    c = model.mean_shape[lm].mean(0)
    s = 200 / np.ptp(model.mean_shape[lm][:, :2], axis=0).max()
    for alpha in ([0.0] * model.n_shape_components, [2.0] + [0.0] * (model.n_shape_components - 1)):
        pts = model.instance(np.array(alpha))[0][lm]
        marks = [eos.core.Landmark(str(i + 1), [float(256 + s * (x - c[0])), float(256 - s * (y - c[1]))])
                 for i, (x, y, _) in enumerate(pts)]
        mesh, _, coeffs, _ = eos.fitting.fit_shape_and_pose(back, marks, mapper, 512, 512, lambda_identity=1.0)
        assert len(mesh.vertices) == model.n_vertices
        assert abs(coeffs[0] - alpha[0]) < 0.6, coeffs[:3]


def test_a_build_of_several_people_flows_within_each_persons_scans(tmp_path, gl_rasteriser, caplog):
    """Four ICT-FaceKit people with their own painted skins, two expression scans each: the
    skin check stops the flow across people, the pairwise agreement finds exactly the four
    pairs, the flow runs within each, and the build is no less consistent than without it."""
    import logging

    from conftest import require_data

    from mmbuild.datasets import ict

    data = ict.load_ict(require_data("ict-facekit", "ict_facekit_light.npz"))
    rng = np.random.default_rng(4)
    scans, truths = [], []
    for p in range(4):
        ident = ict.random_identity(rng, scale=1.5)
        for e in range(2):
            expr = {"browInnerUp_L": 0.8, "browInnerUp_R": 0.8, "browOuterUp_L": 0.6, "browOuterUp_R": 0.6,
                    "jawOpen": 0.3} if e else None
            m, t = ict.make_ict_scan(data, identity=ident, expression=expr, n_vertices=10000, seed=60 + 2 * p + e,
                                     texture_size=512, texture_seed=300 + p, rings=0, name=f"p{p}e{e}")
            scans.append(m)
            truths.append(t.attributes())
    err = {}
    for on in (True, False):
        # (the group's median skin agreement measured 0.24: held below the gate's threshold here)
        cfg = BuildConfig.from_dict({"uv.size": 512, "template.spacing": 2.0, "flow.same_skin": on,
                                     "flow.skin_threshold": 0.3})
        with caplog.at_level(logging.INFO, logger="mmbuild"):
            res = build(scans, tmp_path / f"b{on}", cfg, attributes=truths, rasteriser=gl_rasteriser)
        assert not res.failed
        err[on] = ict.correspondence_error(res).mean
        said = [r.getMessage() for r in caplog.records]
        caplog.clear()
        assert any("flow skipped" in m for m in said)
        if on:
            assert any("4 group(s) of scans share a skin" in m and "p0e0, p0e1; p1e0, p1e1; p2e0, p2e1; p3e0, p3e1"
                       in m for m in said)
            assert sum("flow within 2 scans" in m for m in said) == 4
        else:
            assert not any("share a skin" in m for m in said)
    print(f"\nfour people x 2 expressions: spread {err[False]:.3f} mm without, {err[True]:.3f} mm with the flow "
          "within each person")
    # measured 1.054 vs 1.053 mm at this size: no gain at 512², where the flow's detail is coarse
    # (examples/bench_across_people.py, 10 people x 2 at 1024²: 1.38 -> 1.26 mm); it must not hurt
    assert err[True] < 1.03 * err[False]
