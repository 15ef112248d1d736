"""Fitting a built model to a new scan.

The scan goes through the same registration as the training scans — placement,
unwrap into the build's reference layout, landmark TPS onto the reference
landmarks, resampling at the template's UV positions — and the registered
vertices (those the scan covers) are projected onto the model (Procrustes onto
the model frame, then least squares on the shape and colour components).

Flow refinement is not applied here (it needs the group's reference); with
landmarks the TPS registration is what a fit needs, and the model fills in
the detail.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mmbuild.align.groupwise import landmark_pixels, tps_map
from mmbuild.errors import InputError
from mmbuild.mesh import TexturedMesh
from mmbuild.uv.layout import UVLayout
from mmbuild.uv.resample import Template, resample
from mmbuild.uv.scan import unwrap_scan

__all__ = ["Reference", "load_reference", "FitResult", "fit_scan"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Reference:
    """What a fit needs from a build besides the model: its template and UV layout.

    Attributes
    ----------
    template : Template
    layout : UVLayout
    """

    template: Template
    layout: UVLayout

    @property
    def landmark_pixels(self) -> np.ndarray:
        """(L, 2) reference landmarks in the UV image."""
        return self.template.pixels[self.template.landmark_indices]


def load_reference(path) -> Reference:
    """Read ``template.npz`` written by :func:`mmbuild.build.pipeline.build`.

    Parameters
    ----------
    path : path-like
        The file, or the build's output folder.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "template.npz"
    try:
        with np.load(path, allow_pickle=False) as d:
            lm = d["landmark_indices"]
            t = Template(pixels=d["pixels"], faces=d["faces"], landmark_indices=lm if lm.size else None,
                         size=tuple(int(x) for x in d["size"]))
            layout = UVLayout.from_dict(json.loads(str(d["layout"])))
    except FileNotFoundError:
        raise InputError(path, "not found (is this a build output folder?)") from None
    except (KeyError, ValueError) as exc:
        raise InputError(path, f"is not an mmbuild template file ({exc})") from None
    if t.landmark_indices is None:
        raise InputError(path, "the template has no landmarks; fitting needs them")
    return Reference(t, layout)


@dataclass(frozen=True, eq=False)
class FitResult:
    """A model fitted to a scan.

    Attributes
    ----------
    alpha : (k_s,) float64
        Shape coefficients in standard deviations.
    beta : (k_c,) float64 or None
        Colour coefficients in standard deviations.
    vertices : (n, 3) float64
        The model instance, in the scan's frame.
    colors : (n, 3) float64 or None
    registered : (n, 3) float64
        The scan's registered vertices (scan frame; NaN = not covered).
    present : (n,) bool
    rms : float
        RMS distance between the instance and the registered vertices (scan units).
    """

    alpha: np.ndarray
    beta: np.ndarray | None
    vertices: np.ndarray
    colors: np.ndarray | None
    registered: np.ndarray
    present: np.ndarray
    rms: float


def fit_scan(model, reference: Reference, mesh: TexturedMesh, *, ridge: float | None = None,
             rasteriser=None, min_coverage: float = 0.3) -> FitResult:
    """Fit a model to a landmarked scan.

    Parameters
    ----------
    model : mmbuild.model.model.Model
    reference : Reference
        From :func:`load_reference` on the model's build folder.
    mesh : TexturedMesh
        With as many landmarks as the template.
    ridge : float, optional
        Tikhonov weight of the projection; default the model's noise variance
        (the probabilistic-PCA posterior mean).
    rasteriser : UVRasteriser, optional
    min_coverage : float
        Smallest fraction of the template the scan must cover; below it the fit is
        refused (a partial scan, a scan that is not a face, or one at another scale).

    Returns
    -------
    FitResult
        ``rms`` in the scan's units (millimetres by convention).

    Raises
    ------
    InputError
        Wrong landmark count, or too little of the template covered.
    """
    t = reference.template
    if model.mean_shape.shape[0] != t.n_vertices:
        raise InputError("model", f"has {model.mean_shape.shape[0]} vertices but the template has {t.n_vertices}: "
                                  "use the template.npz of the same build")
    if mesh.landmarks is None or mesh.landmarks.shape[0] != len(t.landmark_indices):
        has = "has no landmarks" if mesh.landmarks is None else f"has {mesh.landmarks.shape[0]}"
        raise InputError(mesh.source, f"needs {len(t.landmark_indices)} landmarks to be fitted; it {has}")
    size = t.size
    images = unwrap_scan(mesh, projection=reference.layout.projection, size=size, layout=reference.layout,
                         rasteriser=rasteriser)
    px = landmark_pixels(images.placement.apply(mesh.landmarks), reference.layout, size)
    m = tps_map(px, reference.landmark_pixels, size)
    imgs = {"shape": images.shape}
    if images.texture is not None:
        imgs["texture"] = images.texture[:, :, :3]
    vals, present, _ = resample(m, t, imgs, mask=images.mask)
    if present.mean() < min_coverage or present.sum() < 3 * max(1, model.n_shape_components):
        raise InputError(mesh.source, f"covers only {100 * present.mean():.1f}% of the model's template "
                                      f"({int(present.sum())} of {present.size} vertices; at least "
                                      f"{100 * min_coverage:.0f}% needed): not a face at the model's scale, "
                                      "or its landmarks are wrong")
    colors = vals.get("texture") if model.has_color else None
    rdg = model.shape_noise_variance if ridge is None else ridge
    proj = model.project(np.nan_to_num(vals["shape"]), mask=present, align=True,
                         colors=None if colors is None else np.nan_to_num(colors), ridge=rdg)
    inst, inst_col = model.instance(proj.alpha, proj.beta)
    placed = proj.to_model.inverse().apply(inst)
    scan_frame = images.placement.invert(placed)
    registered = images.placement.invert(vals["shape"])
    d = np.linalg.norm(scan_frame[present] - registered[present], axis=1)
    rms = float(np.sqrt(np.mean(d ** 2)))
    log.info("%s: fitted %d shape components, rms %.3f mm", mesh.name, model.n_shape_components, rms)
    return FitResult(alpha=proj.alpha, beta=proj.beta, vertices=scan_frame, colors=inst_col,
                     registered=registered, present=present, rms=rms)
