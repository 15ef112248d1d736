"""Issue 11 pieces at the build level: the template region options and the new options'
validation (the alignment pieces are tested in test_align.py / test_tps.py, the whole
benchmark is examples/bench_across_people.py)."""

import re

import numpy as np
import pytest

from mmbuild.build import BuildConfig, reference_layout
from mmbuild.build.template import face_region, jaw_distance
from mmbuild.errors import InputError


def _reference_landmarks(size=256):
    from mmbuild.align.groupwise import landmark_pixels
    from mmbuild.landmarks import canonical_68
    from mmbuild.mesh import TexturedMesh
    from mmbuild.uv.placement import place

    layout = reference_layout("cylindrical")
    lm = canonical_68()
    placed = place(TexturedMesh(lm, np.array([[0, 1, 2]]), landmarks=lm), projection="cylindrical").apply(lm)
    return landmark_pixels(placed, layout, (size, size))


def test_template_regions_are_nested_and_keep_out_what_they_say():
    size = 256
    lm = _reference_landmarks(size)
    covered = np.ones((size, size), bool)
    facing = np.ones((size, size), bool)
    facing[:, :20] = False  # a strip at the side seen end-on
    face = face_region(covered, lm, "face")
    shared = face_region(covered, lm, "shared", facing=facing)
    full = face_region(covered, lm, "all", facing=facing)
    assert (face <= full).all() and (shared <= full).all()
    assert shared.sum() > 1.3 * face.sum()  # forehead, temples, sides beyond the landmark hull
    assert not full[:, :20].any()  # end-on surface beyond the hull is left out
    jaw_bottom = lm[:17, 1].max()
    below = np.arange(size)[:, None] > jaw_bottom + 0.1 * (lm[:, 1].max() - lm[:, 1].min())
    assert not (shared & below).any() and (full & below).any()  # under the chin: "all" only
    # holes the scans do not cover stay out (an open mouth)
    c2 = covered.copy()
    mouth = lm[60:68].mean(0).astype(int)
    c2[mouth[1] - 3: mouth[1] + 3, mouth[0] - 8: mouth[0] + 8] = False
    assert not face_region(c2, lm, "shared", facing=facing)[mouth[1], mouth[0]]


def test_the_region_under_the_chin_stops_at_a_distance_from_the_jaw():
    size = 256
    lm = _reference_landmarks(size)
    covered = np.ones((size, size), bool)
    # a known surface: the image plane itself, 1 unit per pixel (distance = pixel distance)
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    xyz = np.stack([xs, ys, np.zeros_like(xs)], -1)
    jd = jaw_distance(xyz, covered, lm)
    jaw = lm[:17]
    want = np.sqrt(((xyz[..., None, :2] - jaw[None, None]) ** 2).sum(-1)).min(-1)
    assert np.allclose(jd, want, atol=1e-3)
    full = face_region(covered, lm, "all")
    cut = face_region(covered, lm, "all", jaw_mm=jd, below_jaw=12.0)
    assert (cut <= full).all()
    order = np.argsort(jaw[:, 0])
    below = np.arange(size)[:, None] > np.interp(np.arange(size), jaw[order, 0], jaw[order, 1])[None, :]
    gone = full & ~cut
    assert gone.any() and (below & (jd > 12.0))[gone].all()  # only far below the jaw is dropped
    assert (cut & below & (jd <= 12.0)).any()  # what lies near it stays
    assert (cut & below).sum() < (full & below).sum()
    with pytest.raises(ValueError, match="jaw_mm"):
        face_region(covered, lm, "all", jaw_mm=jd[:10], below_jaw=12.0)


@pytest.mark.parametrize("option, value", [("template.region", "head"), ("align.landmark_noise", "on"),
                                           ("align.consensus_passes", -1), ("flow.skin_check", "yes"),
                                           ("align.landmark_flow_error", 0.0)])
def test_new_options_are_validated(option, value):
    with pytest.raises(InputError, match=re.escape(option)):
        BuildConfig.from_dict({option: value})


def test_alignment_options_change_the_alignment_key_and_the_region_does_not():
    base = BuildConfig()
    for k, v in (("align.landmark_noise", "off"), ("flow.skin_check", False), ("align.consensus_passes", 1)):
        assert BuildConfig.from_dict({k: v}).align_key() != base.align_key()
    assert BuildConfig.from_dict({"template.region": "face"}).align_key() == base.align_key()
