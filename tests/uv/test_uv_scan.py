"""Whole-scan UV images on real data (menpo3d's james, Lee Perry-Smith) and on files."""

import numpy as np
import pytest
from conftest import require_data
from scipy import ndimage

from mmbuild.uv.layout import project
from mmbuild.uv.resample import bilinear


def _components(mask):
    lab, n = ndimage.label(mask)
    sizes = np.bincount(lab.ravel())[1:]
    return lab, sizes


def _surface_colour(mesh, points):
    """Colour of the original texture at the surface points nearest to `points`."""
    from mmbuild.mesh import closest_points

    _, tri, bary = closest_points(mesh.vertices, mesh.faces, points)
    uv = (mesh.uv[mesh.faces_uv[tri]] * bary[:, :, None]).sum(1)
    th, tw = mesh.texture.shape[:2]
    px = np.stack([uv[:, 0] * tw - 0.5, (1 - uv[:, 1]) * th - 0.5], 1)
    col, _ = bilinear(mesh.texture, px, mask=np.ones((th, tw), bool))
    return col


@pytest.fixture(scope="module")
def james():
    from mmbuild.io import load_mesh

    return load_mesh(require_data("menpo3d-james", "james.obj"))


def test_james_cylindrical_texture_is_contiguous_and_correct(james, gl_rasteriser):
    from mmbuild.uv.scan import unwrap_scan

    size = 1024
    img = unwrap_scan(james, projection="cylindrical", size=size, rasteriser=gl_rasteriser)
    assert img.placement.method == "coope+procrustes"
    lm_placed = img.placement.apply(james.landmarks)
    lm_px = img.layout.uv_to_pixel(img.layout.to_uv(project(lm_placed, "cylindrical")), (size, size))
    assert (lm_px > 0).all() and (lm_px < size - 1).all()
    lab, sizes = _components(img.mask)
    big = np.argmax(sizes) + 1
    # one contiguous region: every other piece is tiny, and it holds every landmark
    assert sizes.max() > 0.95 * sizes.sum()
    ij = np.rint(lm_px).astype(int)
    assert (lab[ij[:, 1], ij[:, 0]] == big).all()
    # no holes inside the face: the landmark hull is fully covered
    from scipy.spatial import ConvexHull
    from skimage.draw import polygon

    hull = ConvexHull(lm_px)
    rr, cc = polygon(lm_px[hull.vertices, 1], lm_px[hull.vertices, 0], (size, size))
    assert img.mask[rr, cc].mean() > 0.995
    # the UV texture colour at each landmark is the original texture's colour there
    got, ok = bilinear(img.texture, lm_px, mask=img.mask)
    want = _surface_colour(james, james.landmarks)
    assert ok.all()
    diff = np.abs(got - want)
    assert np.median(diff) < 0.02 and np.percentile(diff, 90) < 0.08, (np.median(diff), diff.max())
    assert 0.0 <= img.fold_fraction < 0.05


def test_james_spherical(james, gl_rasteriser):
    from mmbuild.uv.scan import unwrap_scan

    img = unwrap_scan(james, projection="spherical", size=512, rasteriser=gl_rasteriser)
    _, sizes = _components(img.mask)
    assert sizes.max() > 0.95 * sizes.sum()
    assert img.fold_fraction < 0.1


def test_lee_perry_smith_centre_of_mass(gl_rasteriser):
    from mmbuild.io import load_mesh
    from mmbuild.uv.scan import unwrap_scan

    mesh = load_mesh(require_data("lee-perry-smith", "LeePerrySmith.glb"),
                     texture=require_data("lee-perry-smith", "Map-COL.jpg"), flip_v=True)
    assert mesh.landmarks is None
    size = 1024
    img = unwrap_scan(mesh, projection="cylindrical", size=size, rasteriser=gl_rasteriser)
    assert img.placement.method == "centroid+keep"
    # a watertight head: the cylindrical image is one piece
    _, sizes = _components(img.mask)
    assert sizes.max() > 0.98 * sizes.sum()
    # front-facing vertices of the head: UV texture colour = original texture colour
    placed = img.placement.apply(mesh.vertices)
    c = project(placed, "cylindrical")
    from mmbuild.mesh import vertex_normals

    n = vertex_normals(placed, mesh.faces)
    radial = np.stack([np.sin(c[:, 0]), np.zeros(len(c)), np.cos(c[:, 0])], 1)
    # vertices on a seam of the texture atlas have several texture coordinates: skip them
    pairs = np.unique(np.stack([mesh.faces.ravel(), mesh.faces_uv.ravel()], 1), axis=0)
    n_uv = np.bincount(pairs[:, 0], minlength=mesh.n_vertices)
    front = ((np.abs(c[:, 0]) < 1.0) & ((n * radial).sum(1) > 0.7) & (placed[:, 1] > np.median(placed[:, 1]))
             & (n_uv == 1))
    assert front.sum() > 200
    px = img.layout.uv_to_pixel(img.layout.to_uv(c[front]), (size, size))
    got, ok = bilinear(img.texture, px, mask=img.mask)
    # skip vertices hidden under an outer surface where the projection folds
    xyz, _ = bilinear(img.shape, px, mask=img.mask)
    visible = np.linalg.norm(xyz - placed[front], axis=1) < 0.002 * np.ptp(placed, axis=0).max()
    assert visible.mean() > 0.8
    ok &= visible
    want = _surface_colour(mesh, mesh.vertices[front])
    diff = np.abs(got[ok] - want[ok])
    assert ok.mean() > 0.8
    assert np.median(diff) < 0.02 and np.percentile(diff, 90) < 0.06
    _assert_upright_face(img, placed)


def _assert_upright_face(img, placed):
    """Independent of the UV maths: in the UV texture the lips (reddest pixels) lie below the
    brows (darkest pixels) and the nose tip (most forward point) lies between them."""
    tex = np.nan_to_num(img.texture[:, :, :3])
    h, w = img.mask.shape
    tip = placed[np.argmax(placed[:, 2] - 1e3 * (np.abs(placed[:, 0]) > 40))]
    tip_px = img.layout.uv_to_pixel(img.layout.to_uv(project(tip[None], "cylindrical")), (h, w))[0]
    cols = slice(int(tip_px[0] - 0.08 * w), int(tip_px[0] + 0.08 * w))
    rows = slice(int(tip_px[1] - 0.15 * h), int(tip_px[1] + 0.15 * h))
    t, m = tex[rows, cols], img.mask[rows, cols]
    red = (t[:, :, 0] - 0.5 * (t[:, :, 1] + t[:, :, 2]))
    dark = -t.sum(2)
    r_rows = np.argwhere(m & (red >= np.percentile(red[m], 99.5)))[:, 0].mean()
    d_rows = np.argwhere(m & (dark >= np.percentile(dark[m], 99.5)))[:, 0].mean()
    tip_row = tip_px[1] - rows.start
    assert d_rows < tip_row < r_rows, (d_rows, tip_row, r_rows)


def test_save_and_load_round_trip(james, gl_rasteriser, tmp_path):
    from mmbuild.uv.scan import load_uv_images, load_uv_parts, save_uv_images, unwrap_scan

    img = unwrap_scan(james, size=256, rasteriser=gl_rasteriser,
                      attributes={"height": james.vertices[:, 1]})
    files = save_uv_images(tmp_path, img)
    back = load_uv_images(files["json"])
    assert np.array_equal(back.mask, img.mask)
    m = img.mask
    assert np.array_equal(back.shape[m], img.shape[m])  # float32 EXR is lossless
    assert np.abs(back.texture[m] - img.texture[m]).max() < 1e-3  # half
    assert np.abs(back.extras["height"][m] - img.extras["height"][m]).max() < 1e-5
    assert back.layout == img.layout
    assert np.allclose(back.placement.rotation, img.placement.rotation)
    assert not list(tmp_path.glob("*.tmp"))
    for key in ("preview", "mask"):
        assert files[key].stat().st_size > 0
    # some parts only: the same arrays, the extras by name
    parts = load_uv_parts(files["json"], ("mask", "extras", "normal"))
    assert sorted(parts) == ["extras", "mask", "normal"]
    assert np.array_equal(parts["mask"], back.mask) and np.array_equal(parts["normal"][m], back.normals[m])
    assert list(parts["extras"]) == ["height"]
    assert np.array_equal(parts["extras"]["height"], back.extras["height"], equal_nan=True)
    pl = load_uv_parts(files["json"], ("placement",))["placement"]
    assert np.array_equal(pl.rotation, back.placement.rotation) and pl.method == back.placement.method
    assert np.array_equal(pl.translation, back.placement.translation)
    with pytest.raises(ValueError, match="unknown UV image part 'colour'"):
        load_uv_parts(files["json"], ("colour",))
