"""Landmarks refined by local appearance: known shifts of a painted pattern, plain skin left alone,
bad input refused, and real ICT-FaceKit scans (brows, eyes, lips closer to the truth)."""

import numpy as np
import pytest

from meshes import grid_faces
from mmbuild.correspond.appearance import REFINE_CONTRAST, refine_landmarks
from mmbuild.errors import InputError

#: Blob centres (mm) of the painted pattern: the patterned landmarks sit on them.
BLOBS = np.array([[-12.0, 8.0], [10.0, 11.0], [0.0, -9.0], [14.0, -13.0]])


def _sheet(spacing, *, shift=(0.0, 0.0), half=32.0, bend=0.0):
    """A sheet over [-half, half]^2 mm (z = bend * (x^2 + y^2), mm), vertex colours a pattern of
    dark blobs and a red stripe, moved by ``shift`` (mm) along x, y: returns vertices, faces, colours."""
    g = np.arange(-half, half + 1e-9, spacing)
    X, Y = np.meshgrid(g, g)
    x, y = X.ravel(), Y.ravel()
    v = np.stack([x, y, bend * (x ** 2 + y ** 2)], axis=1)
    px, py = x - shift[0], y - shift[1]
    dark = sum(np.exp(-((px - cx) ** 2 + (py - cy) ** 2) / (2 * 2.5 ** 2)) for cx, cy in BLOBS)
    red = np.exp(-((px + 0.6 * py - 4.0) ** 2) / (2 * 2.0 ** 2))
    rgb = np.stack([0.8 - 0.5 * dark + 0.15 * red, 0.6 - 0.5 * dark - 0.1 * red, 0.5 - 0.4 * dark], axis=1)
    return v, grid_faces(len(g), len(g)), np.clip(rgb, 0.0, 1.0)


@pytest.mark.parametrize("shift", [(2.5, -1.5), (-4.0, 3.0), (0.0, 0.0)])
@pytest.mark.parametrize("bend", [0.0, 0.004])
def test_a_shifted_pattern_moves_its_landmarks_by_the_shift(shift, bend):
    """The scan is the reference's sheet on another vertex grid with its paint moved by a known
    shift: landmarks on the blobs, started where the (identity) registration puts them, move by
    that shift; a landmark on plain skin is not matched but carried along with them (or, not
    carried, stays where it was)."""
    Xr, Fr, Cr = _sheet(0.7, bend=bend)
    Vs, Fs, Cs = _sheet(0.55, shift=shift, bend=bend)
    plain = np.array([[-20.0, -22.0]])
    xy = np.vstack([BLOBS, plain])
    lm_ref = np.column_stack([xy, bend * (xy ** 2).sum(1)])
    got = refine_landmarks(Xr, Cr, lm_ref, Xr, Vs, Fs, Cs, lm_ref)
    assert got.moved.tolist() == [True] * len(BLOBS) + [False]
    want = xy + np.asarray(shift)
    # on the flat sheet the shift is exact; on the bowl it is along the surface (a little shorter in x, y)
    tol = 0.3 if bend == 0 else 0.6
    np.testing.assert_allclose(got.landmarks[:, :2], want, atol=tol)
    np.testing.assert_allclose(got.shift, np.hypot(*shift), atol=tol + 0.1)
    assert np.isnan(got.correlation[-1]) and np.all(got.correlation[:len(BLOBS)] > 0.9)
    alone = refine_landmarks(Xr, Cr, lm_ref, Xr, Vs, Fs, Cs, lm_ref, carry=0.0)
    np.testing.assert_array_equal(alone.landmarks[-1], lm_ref[-1])
    assert alone.shift[-1] == 0.0
    # the landmarks lie on the scan's surface
    assert np.abs(got.landmarks[:, 2] - bend * (got.landmarks[:, :2] ** 2).sum(1)).max() < 0.05


def test_refinement_ignores_skin_tone_and_contrast_and_leaves_its_inputs():
    """Normalised correlation: a scan painted darker and with half the contrast gives the same
    answer, one tinted channel by channel one within a search step; the inputs are not modified; a
    contrast threshold above every patch moves nothing."""
    Xr, Fr, Cr = _sheet(0.7)
    Vs, Fs, Cs = _sheet(0.55, shift=(2.0, 1.0))
    lm = np.column_stack([BLOBS, np.zeros(len(BLOBS))])
    before = (Cs.copy(), lm.copy())
    a = refine_landmarks(Xr, Cr, lm, Xr, Vs, Fs, Cs, lm)
    darker = 0.2 + 0.5 * Cs + np.array([0.05, 0.0, -0.05])
    b = refine_landmarks(Xr, Cr, lm, Xr, Vs, Fs, darker, lm)
    np.testing.assert_allclose(a.landmarks, b.landmarks, atol=1e-6)
    tinted = 0.3 + 0.5 * (Cs - 0.5) * np.array([1.1, 0.9, 0.8])
    c = refine_landmarks(Xr, Cr, lm, Xr, Vs, Fs, tinted, lm)
    assert np.linalg.norm(a.landmarks - c.landmarks, axis=1).max() <= 0.75
    np.testing.assert_array_equal(Cs, before[0])
    np.testing.assert_array_equal(lm, before[1])
    none = refine_landmarks(Xr, Cr, lm, Xr, Vs, Fs, Cs, lm, contrast=50.0)
    assert not none.moved.any()
    np.testing.assert_array_equal(none.landmarks, lm)
    assert 0 < REFINE_CONTRAST < 2


def test_refinement_refuses_bad_input_by_name():
    Xr, Fr, Cr = _sheet(2.0)
    lm = np.zeros((2, 3))
    with pytest.raises(InputError, match="deformed.*shape"):
        refine_landmarks(Xr, Cr, lm, Xr[:-1], Xr, Fr, Cr, lm)
    with pytest.raises(InputError, match="landmarks.*shape"):
        refine_landmarks(Xr, Cr, lm, Xr, Xr, Fr, Cr, lm[:1])
    with pytest.raises(InputError, match="scan_colors.*shape"):
        refine_landmarks(Xr, Cr, lm, Xr, Xr, Fr, Cr[:5], lm)
    with pytest.raises(InputError, match="3 colour channels"):
        refine_landmarks(Xr, Cr[:, :2], lm, Xr, Xr, Fr, Cr, lm)
    with pytest.raises(InputError, match="reach"):
        refine_landmarks(Xr, Cr, lm, Xr, Xr, Fr, Cr, lm, reach=0.0)


#: The brows, eyes and lips of the 68 iBUG landmarks (patterned skin).
PATTERNED = np.r_[17:27, 36:68]


@pytest.fixture(scope="module")
def ict_people():
    """Three ICT-FaceKit people (identity weights 1.5 sigma, posed, textured per person), 12k
    vertices each; skipped without ``../shared``."""
    from conftest import require_data

    from mmbuild.datasets import ict

    require_data("ict-facekit")
    data = ict.load_ict(ict.DEFAULT)
    rng = np.random.default_rng(5)
    return [ict.make_ict_scan(data, identity=ict.random_identity(rng, scale=1.5), n_vertices=12000,
                              noise_mm=0.2, seed=40 + i, texture_size=256, texture_seed=40 + i,
                              name=f"p{i}")[0] for i in range(3)]


def _gains(label: str, raw: np.ndarray, fine: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """How much nearer ``truth`` the refined landmarks are (mm): on the patterned skin, and over all."""
    e_raw, e_fine = (np.linalg.norm(x - truth, axis=1) for x in (raw, fine))
    print(f"{label}: brows, eyes, lips {e_raw[PATTERNED].mean():.2f} -> {e_fine[PATTERNED].mean():.2f} mm, "
          f"all {e_raw.mean():.2f} -> {e_fine.mean():.2f} mm")
    return float(e_raw[PATTERNED].mean() - e_fine[PATTERNED].mean()), float(e_raw.mean() - e_fine.mean())


def test_real_scans_brows_eyes_and_lips_move_closer_to_the_truth(ict_people):
    """ICT-FaceKit people (identity weights 1.5 sigma, posed, textured per person): one registered
    onto the others; the appearance-refined brows, eyes and lips are closer to the true landmarks,
    and so is the whole set (the jaw and nose, plain skin, moved with them); the point map is the
    registration's."""
    from mmbuild.correspond.transfer import register_landmarks

    scans = ict_people
    ref = scans[0]
    gain, gain_all = [], []
    for m in scans[1:]:
        raw = register_landmarks(ref, m.replace(landmarks=None), refine_appearance=False)
        fine = register_landmarks(ref, m.replace(landmarks=None))
        np.testing.assert_array_equal(fine.p2p_rs, raw.p2p_rs)
        g, g_all = _gains(f"{m.name}, registered", raw.landmarks, fine.landmarks, m.landmarks)
        gain.append(g)
        gain_all.append(g_all)
    assert min(gain) > 0.0 and np.mean(gain) > 0.2 and np.mean(gain_all) > 0.1


def test_the_switch_reaches_each_scan_and_the_shipped_face_is_never_refined():
    """`transfer_to_each(refine_appearance=False)` gives `register_landmarks(refine_appearance=False)`
    and the default differs; the build's and the CLI's switches are on by default; the shipped
    synthetic face's registrations are not refined (its painted skin is no real face's)."""
    from mmbuild.build.config import CorrespondOptions
    from mmbuild.cli import build_parser
    from mmbuild.correspond.transfer import register_landmarks, shipped_reference, transfer_to_each
    from mmbuild.datasets import synth

    assert CorrespondOptions().appearance is True
    assert build_parser().parse_args(["correspond", "scans", "-o", "out"]).appearance is True
    assert build_parser().parse_args(["correspond", "scans", "-o", "out", "--no-appearance"]).appearance is False
    faces = synth.make_database(2, seed=3, n_vertices=5000, pose="random", atlas="shuffled")
    ref, scan = faces[0].mesh, faces[1].mesh.replace(landmarks=None)
    (_, off), = transfer_to_each(ref, [scan], lambda m: m, mode="register", refine_appearance=False)
    direct = register_landmarks(ref, scan, refine_appearance=False)
    np.testing.assert_allclose(off.landmarks, direct.landmarks, atol=1e-9)
    on = register_landmarks(ref, scan)
    assert np.abs(on.landmarks - off.landmarks).max() > 1e-3
    np.testing.assert_array_equal(on.p2p_rs, off.p2p_rs)
    shipped = shipped_reference()
    np.testing.assert_array_equal(register_landmarks(shipped, scan).landmarks,
                                  register_landmarks(shipped, scan, refine_appearance=False).landmarks)


def test_functional_map_landmarks_are_refined_too(ict_people):
    """ICT-FaceKit people as above, mapped pairwise by functional maps: :func:`refine_transfer`,
    carrying the reference by the maps' point map, brings the brows, eyes and lips (and the whole
    set) closer to the true landmarks and leaves the map as it was."""
    from mmbuild.correspond.transfer import refine_transfer, transfer_to_each

    scans = ict_people
    ref = scans[0]
    maps = transfer_to_each(ref, [m.replace(landmarks=None) for m in scans[1:]], lambda m: m, mode="pairwise",
                            refine_appearance=False)
    gain, gain_all = [], []
    for (m, raw), truth in zip(maps, scans[1:]):
        fine = refine_transfer(ref, m, raw)
        np.testing.assert_array_equal(fine.p2p_rs, raw.p2p_rs)
        assert fine.C_rs is raw.C_rs
        g, g_all = _gains(f"{m.name}, maps", raw.landmarks, fine.landmarks, truth.landmarks)
        gain.append(g)
        gain_all.append(g_all)
    assert min(gain) > 0.0 and np.mean(gain) > 0.3 and np.mean(gain_all) > 0.2


def test_the_switch_reaches_the_map_modes_and_bad_maps_are_refused():
    """`transfer_to_each` in the functional-map modes refines by default (the result is
    :func:`refine_transfer` of the unrefined one), not with ``refine_appearance=False``, never from the
    shipped face; a point map of the wrong length is refused by name."""
    from mmbuild.correspond.transfer import refine_transfer, shipped_reference, transfer_to_each
    from mmbuild.datasets import synth

    faces = synth.make_database(2, seed=3, n_vertices=5000, pose="random", atlas="shuffled")
    ref, scan = faces[0].mesh, faces[1].mesh.replace(landmarks=None)
    for mode in ("pairwise", "groupwise"):
        (_, off), = transfer_to_each(ref, [scan], lambda m: m, mode=mode, refine_appearance=False)
        (_, on), = transfer_to_each(ref, [scan], lambda m: m, mode=mode)
        np.testing.assert_allclose(on.landmarks, refine_transfer(ref, scan, off).landmarks, atol=1e-9)
        assert np.abs(on.landmarks - off.landmarks).max() > 1e-3
        np.testing.assert_array_equal(on.p2p_rs, off.p2p_rs)
    shipped = shipped_reference()
    (_, a), = transfer_to_each(shipped, [scan], lambda m: m, mode="pairwise", refine_appearance=True)
    (_, b), = transfer_to_each(shipped, [scan], lambda m: m, mode="pairwise", refine_appearance=False)
    np.testing.assert_array_equal(a.landmarks, b.landmarks)
    with pytest.raises(InputError, match="p2p_rs"):
        refine_transfer(ref, scan, off.__class__(off.landmarks, off.vertex_ids, off.C_rs, off.p2p_rs[:-1]))
