"""Functional-map landmarks for unlandmarked scans, and the build that uses them."""

import json

import numpy as np
import pytest

from mmbuild.build import BuildConfig, build
from mmbuild.correspond.transfer import spectrum, transfer_landmarks
from mmbuild.datasets import synth
from mmbuild.datasets.metrics import synth_correspondence_error


@pytest.fixture(scope="module")
def faces():
    return synth.make_database(6, seed=3, n_vertices=6000, pose="random", atlas="shuffled")


@pytest.fixture(scope="module")
def spectra(faces, tmp_path_factory):
    cache = tmp_path_factory.mktemp("eig")
    return [spectrum(f.mesh, cache_dir=cache) for f in faces]


def test_landmark_transfer_accuracy_and_no_flip(faces, spectra):
    ref = faces[0].mesh
    scans = [f.mesh.replace(landmarks=None) for f in faces[1:]]
    res = transfer_landmarks(ref, scans, spectra=spectra)
    check_transfer(res, faces)


@pytest.mark.parametrize("orthonormal", [False, True])
def test_groupwise_transfer_has_no_flip(faces, spectra, orthonormal):
    ref = faces[0].mesh
    scans = [f.mesh.replace(landmarks=None) for f in faces[1:]]
    res = transfer_landmarks(ref, scans, spectra=spectra, mode="groupwise", orthonormal=orthonormal)
    # a flipped map would put about all lateral landmarks on the wrong side (held near the
    # orientation-aware pairwise maps, the groupwise maps are as accurate as they are)
    check_transfer(res, faces)


#: Measured 1.00 mm from another synthetic face (the maps: 2.72 mm), 0.73 mm from the shipped one.
REGISTER_BOUND = 1.6


def check_transfer(res, faces, bound=4.5, wrong_side=0.0, n_ref=None):
    errs, flips, n_lateral = [], 0, 0
    for r, f in zip(res, faces[1:]):
        truth = f.mesh.landmarks
        errs.append(np.linalg.norm(r.landmarks - truth, axis=1))
        # left/right in the face's own canonical frame (x = the subject's left)
        x_est = f.to_canonical(r.landmarks)[:, 0]
        x_true = f.to_canonical(truth)[:, 0]
        lateral = np.abs(x_true) > 15.0
        flips += int(np.sum(np.sign(x_est[lateral]) != np.sign(x_true[lateral])))
        n_lateral += int(lateral.sum())
        assert r.p2p_rs.shape == (n_ref or faces[0].mesh.n_vertices,) and r.p2p_rs.max() < f.mesh.n_vertices
    e = np.concatenate(errs)
    print(f"\nlandmark transfer: mean {e.mean():.2f} mm, median {np.median(e):.2f}, "
          f"95th pct {np.percentile(e, 95):.2f} mm; lateral landmarks on the wrong side: {flips}")
    assert flips <= wrong_side * n_lateral
    assert e.mean() < bound


def test_reference_maps_to_itself(faces, spectra):
    ref = faces[0].mesh
    res = transfer_landmarks(ref, [ref.replace(landmarks=None)], spectra=[spectra[0], spectra[0]])
    assert np.linalg.norm(res[0].landmarks - ref.landmarks, axis=1).max() < 3.0


def test_errors_name_the_problem(faces):
    with pytest.raises(ValueError, match="reference needs landmarks"):
        transfer_landmarks(faces[0].mesh.replace(landmarks=None), [faces[1].mesh])
    with pytest.raises(ValueError, match="groupwise"):
        transfer_landmarks(faces[0].mesh, [faces[1].mesh], orthonormal=True)


def _gt_error(res):
    return synth_correspondence_error(res.extras, res.present)


def test_build_with_one_landmarked_reference(tmp_path, gl_rasteriser):
    """10 scans without landmarks get them from the one landmarked reference (registered onto
    each); the model's correspondence error stays near the fully landmarked build's."""
    faces = synth.make_database(11, seed=11, n_vertices=8000, pose="random", atlas="shuffled")
    truth = [{"gt_s": f.st[:, 0], "gt_t": f.st[:, 1]} for f in faces]
    cfg = BuildConfig.from_dict({"uv.size": 512, "template.spacing": 2.0})
    out = {}
    for unl in (False, True):
        scans = [f.mesh.replace(name=f"f{i}", landmarks=f.mesh.landmarks if (i == 0 or not unl) else None)
                 for i, f in enumerate(faces)]
        res = build(scans, tmp_path / f"u{unl}", cfg, attributes=truth, rasteriser=gl_rasteriser)
        assert len(res.names) == len(faces) and not res.failed
        out[unl] = _gt_error(res)
        # uv.projection = "auto": the capsule only when every scan has its own landmarks
        with np.load(tmp_path / f"u{unl}" / "template.npz", allow_pickle=False) as z:
            assert json.loads(str(z["layout"]))["projection"] == ("cylindrical" if unl else "capsule")
    print(f"\nbuild, landmarked: {out[False].mean:.3f} mm; 1 landmarked + {len(faces) - 1} registered: "
          f"{out[True].mean:.3f} mm (ratio {out[True].mean / out[False].mean:.2f})")
    # measured 0.856 vs 0.642 mm (1.33x) with the default registration (0.877 mm before its curvature
    # feature; its smoothing 1e-2;
    # functional maps: 0.926 vs 0.570 mm, 1.62x, at an earlier commit); a first flow round onto the
    # landmarked scan and a second pass from the re-read landmarks. The rest is near the landmarks, exact in the
    # landmarked build (examples/bench_unlandmarked_build.py)
    assert out[True].mean < 1.0 and out[True].mean < 1.75 * out[False].mean
    # the transferred landmarks are cached: a re-run recomputes nothing
    scans = [f.mesh.replace(name=f"f{i}", landmarks=f.mesh.landmarks if i == 0 else None)
             for i, f in enumerate(faces)]
    again = build(scans, tmp_path / "uTrue", cfg, attributes=truth, rasteriser=gl_rasteriser)
    assert again.recomputed == []


def test_shipped_reference_is_a_landmarked_face():
    from mmbuild.correspond.transfer import SHIPPED_REFERENCE_NAME, shipped_reference

    a, b = shipped_reference(), shipped_reference()
    assert a.name == SHIPPED_REFERENCE_NAME and a.landmarks.shape == (68, 3) and a.has_texture
    assert np.array_equal(a.vertices, b.vertices)  # deterministic
    # placed: facing +z, y up (the nose tip in front, the brows above the chin)
    assert a.landmarks[30, 2] > a.landmarks[0, 2] and a.landmarks[19, 1] > a.landmarks[8, 1]


def test_build_without_any_landmarks(tmp_path, gl_rasteriser, caplog):
    """No scan has landmarks: the shipped reference gives them all, and the model's
    correspondence error stays within 1.5x of the fully landmarked build's (issue 12)."""
    import logging

    faces = synth.make_database(8, seed=5, n_vertices=7000, pose="random", atlas="shuffled")
    truth = [{"gt_s": f.st[:, 0], "gt_t": f.st[:, 1]} for f in faces]
    cfg = BuildConfig.from_dict({"uv.size": 512, "template.spacing": 2.0})
    out = {}
    for none in (False, True):
        scans = [f.mesh.replace(name=f"f{i}", landmarks=None if none else f.mesh.landmarks)
                 for i, f in enumerate(faces)]
        with caplog.at_level(logging.INFO, logger="mmbuild.build"):
            res = build(scans, tmp_path / f"n{none}", cfg, attributes=truth, rasteriser=gl_rasteriser)
        assert len(res.names) == len(faces) and not res.failed
        out[none] = _gt_error(res)
    print(f"\nbuild, landmarked: {out[False].mean:.3f} mm; no landmarks at all (shipped reference): "
          f"{out[True].mean:.3f} mm (ratio {out[True].mean / out[False].mean:.2f})")
    assert any("shipped reference" in r.getMessage() for r in caplog.records)
    # measured 0.710 vs 0.529 mm (1.34x) on OpenCV 5.1: no landmark anchors the flow, so each scan's
    # flow is damped by how well two halves of the group agree on it (groupwise_flow's split_half);
    # composed undamped, the rounds added up what does not correspond between these people (0.929 mm,
    # 1.75x). Two more samples: 0.712 / 0.820 against 0.604 / 0.585 mm landmarked (1.18x / 1.40x)
    assert out[True].mean < 1.5 * out[False].mean


def test_a_map_mode_build_without_landmarks_registers_the_shipped_face(tmp_path, gl_rasteriser, caplog):
    """`correspond.mode = "pairwise"` with no landmarked scan: maps from the synthetic face are not
    trusted (hard ICT scans: 35 mm), so the build registers it onto the scans, and says so."""
    import logging

    faces = synth.make_database(2, seed=5, n_vertices=5000, pose="random", atlas="shuffled")
    scans = [f.mesh.replace(name=f"f{i}", landmarks=None) for i, f in enumerate(faces)]
    cfg = BuildConfig.from_dict({"uv.size": 128, "template.spacing": 2.0, "correspond.mode": "pairwise"})
    with caplog.at_level(logging.INFO, logger="mmbuild.build"):
        res = build(scans, tmp_path / "out", cfg, rasteriser=gl_rasteriser)
    assert len(res.names) == 2 and not res.failed
    said = [r.getMessage() for r in caplog.records]
    assert any("correspond.mode = 'pairwise' needs a landmarked scan" in m for m in said)
    assert any("registered landmarks for 2 scan(s) from reference mmbuild-mean-face" in m for m in said)
    for i, f in enumerate(faces):
        got = np.load(tmp_path / "out" / "cache" / "correspond" / f"f{i}.landmarks.npy")
        assert np.linalg.norm(got - f.mesh.landmarks, axis=1).mean() < 2.5


def test_registration_departure_known_answers(faces):
    """Zero for a similarity copy of the reference, about the bend for a bent copy."""
    from mmbuild.correspond.transfer import LandmarkTransfer, registration_departure

    ref = faces[0].mesh
    n = ref.n_vertices
    ident = LandmarkTransfer(landmarks=ref.landmarks, vertex_ids=np.zeros(68, np.int64), C_rs=None,
                             p2p_rs=np.arange(n))
    a = np.deg2rad(25.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    moved = ref.replace(vertices=1.3 * ref.vertices @ R.T + [10.0, -40.0, 7.0])
    assert registration_departure(ref, moved, ident) < 1e-9
    # a bend of 4 mm along z (a rigid-free pattern: +4 mm on one side of the nose, -4 on the other)
    x = ref.vertices[:, 0] - ref.landmarks[30, 0]
    bent = ref.replace(vertices=ref.vertices + np.stack([0 * x, 0 * x, 4.0 * np.sign(x)], axis=1))
    assert 2.0 < registration_departure(ref, bent, ident) < 4.0
    with pytest.raises(ValueError, match="fewer than 10 vertices"):
        registration_departure(ref, moved, ident, radius=1e-3)


def test_a_second_scan_that_fails_to_load_leaves_the_shipped_reference(caplog):
    """try_stepping_stone: a second scan that cannot be loaded is no choice (None, the shipped
    face for every scan), logged with both scans named; the stone is not registered."""
    import logging

    from mmbuild.correspond.transfer import try_stepping_stone
    from mmbuild.errors import InputError

    stone = synth.make_face(seed=3, n_vertices=3000, name="a0").mesh

    def broken():
        raise InputError("b1.obj", "has no faces")

    with caplog.at_level(logging.WARNING, logger="mmbuild.correspond.transfer"):
        assert try_stepping_stone(stone, broken, "b1") is None
    said = [r.getMessage() for r in caplog.records]
    assert any("stepping stone a0 not tried (b1: b1.obj: has no faces)" in m for m in said), said


def test_no_landmarks_one_person_goes_through_a_stepping_stone(tmp_path, gl_rasteriser, caplog):
    """Three unlandmarked scans of one person far from the mean face: the first, landmarked from
    the shipped face, is nearer the others than the shipped face is, so it lands them, and they
    then share its landmark error (same person: the second registration adds little)."""
    import logging

    rng = np.random.default_rng(7)
    ident = synth.random_identity(rng, scale=2.5)
    faces = [synth.make_face(identity=ident, seed=100 + i, n_vertices=6000, pose="random", atlas="shuffled",
                             name=f"p{i}") for i in range(3)]
    scans = [f.mesh.replace(name=f"p{i}", landmarks=None) for i, f in enumerate(faces)]
    cfg = BuildConfig.from_dict({"uv.size": 256, "template.spacing": 2.0})
    with caplog.at_level(logging.INFO, logger="mmbuild"):
        res = build(scans, tmp_path / "b", cfg, rasteriser=gl_rasteriser)
    assert len(res.names) == 3 and not res.failed
    said = [r.getMessage() for r in caplog.records if "registration departure" in r.getMessage()]
    assert said and "p0 is the reference of the others" in said[0], said
    # the per-reference count names the two scans landmarked while the reference was chosen
    assert any("registered landmarks for 1 scan(s) from reference p0" in r.getMessage()
               and "(and 2 while choosing the reference: p0, p1)" in r.getMessage() for r in caplog.records)
    info = json.loads((tmp_path / "b" / "cache" / "correspond" / "stepping-stone.json").read_text())
    assert info["stone"] and info["departure_stone"] < info["departure_shipped"]
    err = []
    for i, f in enumerate(faces):
        got = np.load(tmp_path / "b" / "cache" / "correspond" / f"p{i}.landmarks.npy", allow_pickle=False)
        err.append(f.to_canonical(got) - f.to_canonical(f.mesh.landmarks))
    e0 = np.linalg.norm(err[0], axis=1).mean()
    for e in err[1:]:
        # the common part is p0's own error from the shipped face
        assert np.linalg.norm(e - err[0], axis=1).mean() < 0.5 * e0 + 1.0
    print(f"\nstepping stone: departure {info['departure_stone']:.2f} vs {info['departure_shipped']:.2f} mm; "
          f"p0 landmark error {e0:.2f} mm, others from it "
          + ", ".join(f"{np.linalg.norm(e - err[0], axis=1).mean():.2f}" for e in err[1:]) + " mm apart")


def test_feature_matches_sharpen_a_build_of_one_person(tmp_path, gl_rasteriser, caplog):
    """One person in six expressions, only the neutral scan landmarked: SIFT matches with it
    (equation 9 + 3-cycle filtered) join the functional-map landmarks as TPS control points."""
    import logging

    rng = np.random.default_rng(7)
    identity = rng.standard_normal(8)
    faces = [synth.make_face(identity=identity, expression=None if i == 0 else synth.random_expression(rng),
                             n_vertices=9000, seed=20 + i, pose="random", name=f"e{i}") for i in range(6)]
    truth = [{"gt_s": f.st[:, 0], "gt_t": f.st[:, 1]} for f in faces]
    err = {}
    for name, unl, fm in (("landmarked", False, False), ("fmaps", True, False), ("fmaps+matches", True, True)):
        scans = [f.mesh.replace(name=f"e{i}", landmarks=f.mesh.landmarks if (i == 0 or not unl) else None)
                 for i, f in enumerate(faces)]
        cfg = BuildConfig.from_dict({"uv.size": 512, "template.spacing": 2.0, "align.feature_matches": fm,
                                     "correspond.mode": "pairwise"})
        with caplog.at_level(logging.INFO, logger="mmbuild.build"):
            res = build(scans, tmp_path / name, cfg, attributes=truth, rasteriser=gl_rasteriser)
        assert not res.failed
        err[name] = _gt_error(res).mean
    counts = [int(r.getMessage().split("->")[1].split()[0]) for r in caplog.records
              if "control points" in r.getMessage()]
    print("\none person, 6 expressions: " + ", ".join(f"{k} {v:.3f} mm" for k, v in err.items())
          + f"; control points per scan {counts}")
    # measured 0.743 / 0.639 / 0.472 mm; 283-419 control points per scan
    assert len(counts) == 5 and min(counts) >= 30
    assert err["fmaps+matches"] < 0.85 * err["fmaps"] and err["fmaps+matches"] < err["landmarked"]


def test_cli_build_with_feature_matches_from_files(tmp_path, caplog):
    """Scan files, only the first with a landmark sidecar: `mmbuild build --feature-matches`
    transfers landmarks, matches features with the landmarked scan and writes the model."""
    import logging

    from mmbuild.cli import main
    from mmbuild.io import save_landmarks, save_mesh_obj

    rng = np.random.default_rng(7)
    identity = rng.standard_normal(8)
    scans = tmp_path / "scans"
    scans.mkdir()
    for i in range(3):
        f = synth.make_face(identity=identity, expression=None if i == 0 else synth.random_expression(rng),
                            n_vertices=5000, seed=20 + i, pose="random", name=f"e{i}")
        save_mesh_obj(scans / f"e{i}.obj", f.mesh.replace(landmarks=None))
        if i == 0:
            save_landmarks(scans / "e0.ljson", f.mesh.landmarks)
    with caplog.at_level(logging.INFO, logger="mmbuild.build"):
        rc = main(["build", str(scans), "-o", str(tmp_path / "out"), "--size", "256", "--feature-matches",
                   "--correspond", "pairwise", "--workers", "1"])
    assert rc == 0 and (tmp_path / "out" / "model.h5").is_file()
    assert not (tmp_path / "out" / "failed.json").exists()
    counts = [int(r.getMessage().split("->")[1].split()[0]) for r in caplog.records
              if "control points" in r.getMessage()]
    assert len(counts) == 2 and min(counts) >= 20


def test_gmds_landmarks_for_a_build_of_one_person(tmp_path, gl_rasteriser, caplog):
    """`correspond.mode = "gmds"`: the functional-map landmarks of one person's expression scans
    refined by GMDS; the build runs, says so, and its landmarks are as good as the maps' (the
    synthetic expressions are not isometries, so GMDS is not expected to beat them much)."""
    import logging

    rng = np.random.default_rng(8)
    identity = rng.standard_normal(8)
    faces = [synth.make_face(identity=identity, expression=None if i == 0 else synth.random_expression(rng),
                             n_vertices=9000, seed=40 + i, pose="random", name=f"g{i}") for i in range(4)]
    scans = [f.mesh.replace(name=f"g{i}", landmarks=f.mesh.landmarks if i == 0 else None) for i, f in enumerate(faces)]
    truth = [{"gt_s": f.st[:, 0], "gt_t": f.st[:, 1]} for f in faces]
    lm_err = {}
    for mode in ("pairwise", "gmds"):
        cfg = BuildConfig.from_dict({"uv.size": 256, "template.spacing": 2.0, "correspond.mode": mode})
        with caplog.at_level(logging.INFO, logger="mmbuild.build"):
            res = build(scans, tmp_path / mode, cfg, attributes=truth, rasteriser=gl_rasteriser)
        assert not res.failed
        got = [np.load(tmp_path / mode / "cache" / "correspond" / f"g{i}.landmarks.npy") for i in (1, 2, 3)]
        lm_err[mode] = float(np.mean([np.linalg.norm(g - f.mesh.landmarks, axis=1).mean()
                                      for g, f in zip(got, faces[1:])]))
    assert any("functional-map + GMDS landmarks for 3 scan(s)" in r.getMessage() for r in caplog.records)
    print(f"\none person, 3 expression scans: landmark error fmaps {lm_err['pairwise']:.2f} mm, "
          f"fmaps + GMDS {lm_err['gmds']:.2f} mm")
    assert lm_err["gmds"] < 1.25 * lm_err["pairwise"] and lm_err["gmds"] < 4.0


def test_registration_transfer_accuracy_and_no_flip(faces):
    """`register_landmarks`: the reference placed on each posed scan without landmarks and
    registered onto it carries its landmarks to a few millimetres, never to the wrong side."""
    from mmbuild.correspond.transfer import register_landmarks

    ref = faces[0].mesh
    res = [register_landmarks(ref, f.mesh.replace(landmarks=None)) for f in faces[1:]]
    assert all(r.C_rs is None for r in res)
    check_transfer(res, faces, bound=REGISTER_BOUND)
    with pytest.raises(ValueError, match="reference needs landmarks"):
        register_landmarks(ref.replace(landmarks=None), faces[1].mesh)


def test_dense_reference_is_registered_as_a_copy(faces):
    """Above 1.5 ``reference_vertices``, `register_landmarks` deforms a vertex-clustered copy of the
    reference (made once, its landmarks kept) and carries the point map back through the
    clustering: the landmarks and the point map stay about as good as from the full reference
    (point map: anatomical distance on the mean face between each reference vertex and its match)."""
    from mmbuild.correspond.transfer import register_landmarks, registration_basis, registration_reference
    from mmbuild.datasets.synth.surface import evaluate

    ref = faces[0].mesh
    work = registration_reference(ref, copy_vertices=2500)
    assert registration_reference(ref, copy_vertices=2500) is work  # kept for the next scan
    assert 0.8 * 2500 <= work.mesh.n_vertices <= 1.2 * 2500
    np.testing.assert_array_equal(work.mesh.landmarks, ref.landmarks)
    assert work.labels.shape == (ref.n_vertices,) and work.labels.min() >= 0
    assert work.labels.max() < work.mesh.n_vertices and work.colors.shape == (work.mesh.n_vertices, 3)
    # each reference vertex was merged into a copy vertex within a cluster's size of it
    assert np.linalg.norm(ref.vertices - work.mesh.vertices[work.labels], axis=1).max() < 6.0
    for n in (ref.n_vertices, ref.n_vertices // 1.5 + 1):  # not worth a copy
        small = registration_reference(ref, copy_vertices=int(n))
        assert small.mesh is ref and small.labels is None

    def p2p_error(tr, f):
        here = evaluate(faces[0].st)
        there = evaluate(f.st[tr.p2p_rs])
        return float(np.linalg.norm(here - there, axis=1).mean())

    scans = [f.mesh.replace(landmarks=None) for f in faces[1:3]]
    full = [register_landmarks(ref, m) for m in scans]
    copy = [register_landmarks(ref, m, reference_vertices=2500) for m in scans]
    check_transfer(copy, faces[:3], bound=REGISTER_BOUND)
    for a, b, f in zip(full, copy, faces[1:3]):
        ea, eb = p2p_error(a, f), p2p_error(b, f)
        print(f"point map error: full reference {ea:.2f} mm, copy {eb:.2f} mm")
        assert eb < 1.5 * ea + 0.5
    with pytest.raises(ValueError, match="basis.*registration_basis"):
        register_landmarks(ref, scans[0], reference_vertices=2500, basis=registration_basis(faces[1].mesh))


def test_registration_knobs_reach_each_scan_and_colours_go_unused_at_weight_0(faces):
    """`transfer_to_each(mode="register")` passes its registration knobs to each scan's
    `register_landmarks` (same answers), and at ``color_weight=0`` a scan's colours play no part
    (same answers with the texture stripped); the build's defaults are the library's."""
    from mmbuild.build.config import CorrespondOptions
    from mmbuild.correspond.transfer import (REGISTER_COLOR_WEIGHT, REGISTER_SHAPE_WEIGHT, register_landmarks,
                                             transfer_to_each)

    assert (CorrespondOptions().color_weight, CorrespondOptions().shape_weight) == (REGISTER_COLOR_WEIGHT,
                                                                                  REGISTER_SHAPE_WEIGHT)
    # (and `mmbuild correspond`'s, written out there so that the parser need not import the build)
    from mmbuild.cli import build_parser
    args = build_parser().parse_args(["correspond", "scans", "-o", "out"])
    assert (args.color_weight, args.shape_weight) == (REGISTER_COLOR_WEIGHT, REGISTER_SHAPE_WEIGHT)
    ref, scan = faces[0].mesh, faces[1].mesh.replace(landmarks=None)
    assert scan.has_texture
    knobs = {"color_weight": 0.0, "shape_weight": 0.0, "reference_vertices": 2500}
    (_, each), = transfer_to_each(ref, [scan], lambda m: m, mode="register", **knobs)
    direct = register_landmarks(ref, scan, **knobs)
    bare = register_landmarks(ref, scan.replace(texture=None, uv=None, faces_uv=None), **knobs)
    for other in (direct, bare):
        np.testing.assert_allclose(each.landmarks, other.landmarks, atol=1e-9)
        np.testing.assert_array_equal(each.p2p_rs, other.p2p_rs)
    coloured = register_landmarks(ref, scan, shape_weight=0.0, reference_vertices=2500)
    assert np.abs(coloured.landmarks - each.landmarks).max() > 1e-3  # the weight does act


def test_registration_from_the_shipped_reference(faces):
    """The shipped synthetic face registered onto posed synthetic scans of other people."""
    from mmbuild.correspond.transfer import register_landmarks, shipped_reference

    ref = shipped_reference()
    res = [register_landmarks(ref, f.mesh.replace(landmarks=None)) for f in faces[1:]]
    check_transfer(res, faces, bound=REGISTER_BOUND, n_ref=ref.n_vertices)


def _unlandmarked_folder(tmp_path, faces):
    """A folder ``scans`` of OBJ files ``s{i}.obj``, the faces without their landmark files."""
    from mmbuild.io import save_mesh_obj

    scans = tmp_path / "scans"
    scans.mkdir()
    for i, f in enumerate(faces):
        save_mesh_obj(scans / f"s{i}.obj", f.mesh.replace(landmarks=None))
    return scans


def test_cli_correspond_without_any_landmarks(tmp_path, capfd):
    """`mmbuild correspond` on a folder with no landmark file: the shipped reference is
    registered onto every scan, which gets its 68 landmarks (a few mm from the truth)."""
    from mmbuild.cli import main
    from mmbuild.io import load_landmarks

    faces = synth.make_database(2, seed=9, n_vertices=5000, pose="random")
    scans = _unlandmarked_folder(tmp_path, faces)
    assert main(["correspond", str(scans), "-o", str(tmp_path / "out"), "-q"]) == 0
    said = capfd.readouterr().out
    assert "registration from the shipped reference mmbuild-mean-face to 2 scan(s)" in said
    for i, f in enumerate(faces):
        lm = load_landmarks(tmp_path / "out" / f"s{i}.ljson")
        assert np.linalg.norm(lm - f.mesh.landmarks, axis=1).mean() < 2.5
        assert (tmp_path / "out" / f"s{i}.p2p.npy").is_file()
        assert not (tmp_path / "out" / f"s{i}.fmap.npy").exists()
    assert main(["correspond", str(scans), "-o", str(tmp_path / "o2"), "-q", "--groupwise"]) == 2
    assert "--groupwise" in capfd.readouterr().err
    # maps need a landmarked scan: from the shipped face the scans are registered, and it says so
    assert main(["correspond", str(scans), "-o", str(tmp_path / "maps"), "-q", "--method", "fmaps"]) == 0
    said = capfd.readouterr()
    assert "--method fmaps needs a landmarked scan" in said.err and "registration from the shipped" in said.out
    for i in range(len(faces)):
        np.testing.assert_array_equal(load_landmarks(tmp_path / "maps" / f"s{i}.ljson"),
                                      load_landmarks(tmp_path / "out" / f"s{i}.ljson"))
    # geometry only: other landmarks, as near the truth
    assert main(["correspond", str(scans), "-o", str(tmp_path / "geo"), "-q", "--color-weight", "0"]) == 0
    for i, f in enumerate(faces):
        lm, geo = (load_landmarks(tmp_path / d / f"s{i}.ljson") for d in ("out", "geo"))
        assert np.abs(geo - lm).max() > 1e-3 and np.linalg.norm(geo - f.mesh.landmarks, axis=1).mean() < 2.5
    with pytest.raises(SystemExit) as e:
        main(["correspond", str(scans), "-o", str(tmp_path / "o3"), "--shape-weight", "-1"])
    assert e.value.code == 2 and "--shape-weight" in capfd.readouterr().err


def test_cli_correspond_goes_through_a_stepping_stone(tmp_path, capfd):
    """`mmbuild correspond` with no landmark file and three scans of one person far from the mean
    face: like the build, it lands the first scan from the shipped face and the others from that
    scan, which say so; the others' landmarks then share the first scan's error."""
    from mmbuild.cli import main
    from mmbuild.io import load_landmarks

    rng = np.random.default_rng(7)
    ident = synth.random_identity(rng, scale=2.5)
    faces = [synth.make_face(identity=ident, seed=100 + i, n_vertices=6000, pose="random", name=f"s{i}")
             for i in range(3)]
    scans = _unlandmarked_folder(tmp_path, faces)
    assert main(["correspond", str(scans), "-o", str(tmp_path / "out"), "-q"]) == 0
    said = capfd.readouterr().out
    assert "registration from s0.obj (its landmarks from the shipped reference mmbuild-mean-face) to 3 scan(s)" in said
    err = [f.to_canonical(load_landmarks(tmp_path / "out" / f"s{i}.ljson")) - f.to_canonical(f.mesh.landmarks)
           for i, f in enumerate(faces)]
    e0 = np.linalg.norm(err[0], axis=1).mean()
    for e in err[1:]:
        assert np.linalg.norm(e - err[0], axis=1).mean() < 0.5 * e0 + 1.0


def test_shipped_reference_registers_onto_a_real_scan_in_any_pose():
    """menpo3d's real James scan (BSD-3), its landmark file withheld and turned by 120°: the
    shipped synthetic face lands its landmarks a few mm from the hand-placed ones (measured mean
    6.0 mm, median 4.5, the same for 0°, 20°, 90° and 180°; functional maps from the same
    reference: 119 mm)."""
    from conftest import require_data

    from mmbuild.correspond.transfer import register_landmarks, shipped_reference
    from mmbuild.datasets.synth.faces import _rotation
    from mmbuild.io import load_landmarks, load_mesh

    scan = load_mesh(require_data("menpo3d-james", "james.obj"))
    truth = load_landmarks(require_data("menpo3d-james", "james.ljson"))
    R, t = _rotation(*np.deg2rad([120.0, 30.0, -50.0])), np.array([300.0, -20.0, 45.0])
    moved = scan.replace(vertices=scan.vertices @ R.T + t, landmarks=None)
    tr = register_landmarks(shipped_reference(), moved)
    err = np.linalg.norm(tr.landmarks - (truth @ R.T + t), axis=1)
    print(f"\nshipped reference on James at 120°: landmark error mean {err.mean():.2f} mm, "
          f"median {np.median(err):.2f} mm")
    assert err.mean() < 8.0 and np.median(err) < 6.0
    # the inner face (brows, nose, eyes, mouth) is closer than the jaw contour
    assert err[17:].mean() < err.mean()
