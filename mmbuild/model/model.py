"""Morphable model construction: Procrustes alignment, PCA with missing data, the model type.

The input of this stage is a set of ``N`` registered meshes that share one template
topology (vertex ``j`` of every mesh is the same anatomical point), possibly with some
vertices missing (holes in a scan, regions the correspondence step could not reach),
plus optional per-vertex colours. The output is a linear statistical model in the
sense of Blanz & Vetter / the Basel Face Model / statismo::

    shape(alpha) = mean_shape + sum_j alpha_j * sqrt(shape_variances[j]) * shape_components[j]
    color(beta)  = mean_color + sum_j beta_j  * sqrt(color_variances[j]) * color_components[j]

with ``alpha, beta ~ N(0, I)`` and components orthonormal when flattened (xyz or rgb
interleaved, i.e. ``components.reshape(k, 3 * n)`` has orthonormal rows). As in statismo,
the model is a probabilistic PCA (Tipping & Bishop 1999): the covariance it describes is
``U diag(variances) U^T + noise_variance * I``.

Steps
-----
1. :func:`generalised_procrustes` removes pose (rotation, translation and, by default,
   scale) from the shapes, using only the vertices present in each shape.
2. :func:`pca` finds the principal subspace. With missing entries it uses iterative
   SVD imputation ("EM-PCA" / SVD-impute; Troyanskaya et al. 2001, Ilin & Raiko 2010):
   missing entries start at the column mean, a rank-``k`` PCA is fitted, missing entries
   are replaced by their rank-``k`` reconstruction, and this repeats until the imputed
   values stop changing. When the dimension ``D`` exceeds the number of samples ``N``
   (always, for face meshes) the eigenproblem is solved on the ``N x N`` Gram matrix.
3. :func:`build_model` runs both on shapes and colours and returns a :class:`Model`.

Units are those of the input (millimetres by convention); see
:func:`generalised_procrustes` for how the similarity mode keeps them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mmbuild.errors import InputError
from mmbuild.geometry.procrustes import Similarity, _umeyama
from mmbuild.mesh import TexturedMesh
from mmbuild.model.pca import pca
from mmbuild.model.procrustes import _ALIGNMENTS, _check_shapes_and_mask, generalised_procrustes

__all__ = ['Projection', 'Sample', 'Model', 'build_model', 'add_expression_model']

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------
# The model
# --------------------------------------------------------------------------------------

class Projection(NamedTuple):
    """Result of :meth:`Model.project`.

    Attributes
    ----------
    alpha : (k_s,) float64
        Shape coefficients (standard deviations if ``normalized``).
    beta : (k_c,) float64 or None
        Colour coefficients, None when no colours were given.
    to_model : Similarity
        Maps the input vertices into the model frame (identity without alignment).
    shape_rms : float
        RMS distance, over the present vertices, between the aligned input and the
        model reconstruction (input units).
    """

    alpha: np.ndarray
    beta: np.ndarray | None
    to_model: Similarity
    shape_rms: float


class Sample(NamedTuple):
    """Result of :meth:`Model.sample`: ``vertices (n, 3)``, ``colors (n, 3) or None``,
    ``alpha (k_s,)``, ``beta (k_c,)`` (coefficients in standard deviations)."""

    vertices: np.ndarray
    colors: np.ndarray | None
    alpha: np.ndarray
    beta: np.ndarray


def _readonly(a: np.ndarray) -> np.ndarray:
    v = a.view()
    v.flags.writeable = False
    return v


@dataclass(frozen=True, eq=False, kw_only=True)
class Model:
    """A 3D morphable model: linear (PPCA) models of shape and per-vertex colour.

    Arrays are stored as read-only views (float64 / int64 inputs are not copied).
    Components are orthonormal when flattened:
    ``shape_components.reshape(k_s, 3 * n)`` has orthonormal rows, xyz interleaved per
    vertex (the statismo / Basel Face Model layout); the same for colour (rgb).

    Attributes
    ----------
    mean_shape : (n, 3) float64
        Mean vertex positions (input units, millimetres by convention).
    shape_components : (k_s, n, 3) float64
    shape_variances : (k_s,) float64
        Variance (mm^2) along each shape component, non-increasing.
    faces : (m, 3) int64
        Template triangles, counter-clockwise seen from outside.
    mean_color : (n, 3) float64 or None
        Mean per-vertex RGB in [0, 1]; None for a shape-only model.
    color_components : (k_c, n, 3) float64
        Empty (0, n, 3) for a shape-only model.
    color_variances : (k_c,) float64
    shape_noise_variance : float
        PPCA isotropic noise of the shape model (mm^2).
    color_noise_variance : float
    landmark_indices : (L,) int64 or None
        Template landmarks as vertex ids.
    alignment : {"similarity", "rigid", "none"}
        How training shapes were aligned; :meth:`project` aligns the same way.
    expression_mean : (n, 3) float64 or None
        Mean expression offset (zero for mmbuild's models, whose expression part is built
        from offsets to each subject's neutral scan); None without an expression part.
    expression_components : (k_e, n, 3) float64
        Expression offsets (orthonormal when flattened); empty without an expression part.
    expression_variances : (k_e,) float64
    expression_noise_variance : float
    """

    mean_shape: np.ndarray
    shape_components: np.ndarray
    shape_variances: np.ndarray
    faces: np.ndarray
    mean_color: np.ndarray | None = None
    color_components: np.ndarray | None = None
    color_variances: np.ndarray | None = None
    shape_noise_variance: float = 0.0
    color_noise_variance: float = 0.0
    landmark_indices: np.ndarray | None = None
    alignment: str = "similarity"
    expression_mean: np.ndarray | None = None
    expression_components: np.ndarray | None = None
    expression_variances: np.ndarray | None = None
    expression_noise_variance: float = 0.0

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        mean = np.asarray(self.mean_shape, dtype=np.float64)
        if mean.ndim != 2 or mean.shape[1] != 3 or mean.shape[0] == 0:
            raise InputError("mean_shape", f"must have shape (n, 3), got {mean.shape}")
        n = mean.shape[0]
        comps = np.asarray(self.shape_components, dtype=np.float64)
        if comps.ndim != 3 or comps.shape[1:] != (n, 3):
            raise InputError("shape_components", f"must have shape (k, {n}, 3), got {comps.shape}")
        var = np.asarray(self.shape_variances, dtype=np.float64)
        if var.shape != (comps.shape[0],):
            raise InputError("shape_variances", f"must have shape ({comps.shape[0]},), got {var.shape}")
        if not (np.isfinite(var).all() and (var >= 0).all()):
            raise InputError("shape_variances", "must be finite and non-negative")
        faces = np.asarray(self.faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
            raise InputError("faces", f"must be integer with shape (m, 3), got {faces.shape} {faces.dtype}")
        faces = faces.astype(np.int64, copy=False)
        if faces.size and (faces.min() < 0 or faces.max() >= n):
            raise InputError("faces", f"index vertices outside 0..{n - 1}")
        if self.mean_color is None:
            if self.color_components is not None and np.asarray(self.color_components).size:
                raise InputError("color_components", "given without mean_color")
            cmean = None
            ccomps = np.zeros((0, n, 3))
            cvar = np.zeros(0)
        else:
            cmean = np.asarray(self.mean_color, dtype=np.float64)
            if cmean.shape != (n, 3):
                raise InputError("mean_color", f"must have shape ({n}, 3), got {cmean.shape}")
            ccomps = (np.zeros((0, n, 3)) if self.color_components is None
                      else np.asarray(self.color_components, dtype=np.float64))
            if ccomps.ndim != 3 or ccomps.shape[1:] != (n, 3):
                raise InputError("color_components", f"must have shape (k, {n}, 3), got {ccomps.shape}")
            cvar = (np.zeros(0) if self.color_variances is None
                    else np.asarray(self.color_variances, dtype=np.float64))
            if cvar.shape != (ccomps.shape[0],):
                raise InputError("color_variances", f"must have shape ({ccomps.shape[0]},), got {cvar.shape}")
            if not (np.isfinite(cvar).all() and (cvar >= 0).all()):
                raise InputError("color_variances", "must be finite and non-negative")
        lm = self.landmark_indices
        if lm is not None:
            lm = np.asarray(lm)
            if lm.ndim != 1 or not np.issubdtype(lm.dtype, np.integer):
                raise InputError("landmark_indices",
                                 f"must be a 1-D integer array, got {lm.shape} {lm.dtype}")
            lm = lm.astype(np.int64, copy=False)
            if lm.size and (lm.min() < 0 or lm.max() >= n):
                raise InputError("landmark_indices", f"must be vertex ids in 0..{n - 1}")
        emean, ecomps, evar = _check_expression(self.expression_mean, self.expression_components,
                                                self.expression_variances, n)
        if self.alignment not in _ALIGNMENTS:
            raise InputError("alignment", f"must be one of {_ALIGNMENTS}, got {self.alignment!r}")
        for name, value in (("shape_noise_variance", self.shape_noise_variance),
                            ("color_noise_variance", self.color_noise_variance),
                            ("expression_noise_variance", self.expression_noise_variance)):
            if not (np.isfinite(value) and value >= 0):
                raise InputError(name, f"must be finite and non-negative, got {value!r}")
            set_(name, float(value))
        set_("mean_shape", _readonly(mean))
        set_("shape_components", _readonly(comps))
        set_("shape_variances", _readonly(var))
        set_("faces", _readonly(faces))
        set_("mean_color", None if cmean is None else _readonly(cmean))
        set_("color_components", _readonly(ccomps))
        set_("color_variances", _readonly(cvar))
        set_("landmark_indices", None if lm is None else _readonly(lm))
        set_("expression_mean", None if emean is None else _readonly(emean))
        set_("expression_components", _readonly(ecomps))
        set_("expression_variances", _readonly(evar))

    # ---- sizes ------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return int(self.mean_shape.shape[0])

    @property
    def n_shape_components(self) -> int:
        return int(self.shape_components.shape[0])

    @property
    def n_color_components(self) -> int:
        return int(self.color_components.shape[0])

    @property
    def has_color(self) -> bool:
        return self.mean_color is not None

    @property
    def has_expression(self) -> bool:
        return self.expression_mean is not None

    @property
    def n_expression_components(self) -> int:
        return int(self.expression_components.shape[0])

    @property
    def expression_std(self) -> np.ndarray:
        """(k_e,) standard deviations of the expression components."""
        return np.sqrt(self.expression_variances)

    @property
    def shape_std(self) -> np.ndarray:
        """(k_s,) standard deviations of the shape components."""
        return np.sqrt(self.shape_variances)

    @property
    def color_std(self) -> np.ndarray:
        """(k_c,) standard deviations of the colour components."""
        return np.sqrt(self.color_variances)

    # ---- synthesis --------------------------------------------------------------------
    @staticmethod
    def _coefficients(c, k: int, std: np.ndarray, normalized: bool, name: str) -> np.ndarray:
        if c is None:
            return np.zeros(k)
        c = np.atleast_1d(np.asarray(c, dtype=np.float64))
        if c.ndim != 1 or c.shape[0] > k:
            raise InputError(name, f"must be a vector of at most {k} coefficients, got shape {c.shape}")
        if not np.isfinite(c).all():
            raise InputError(name, "contains NaN/inf")
        out = np.zeros(k)
        out[: c.shape[0]] = c
        return out * std if normalized else out

    def instance(self, alpha=None, beta=None, gamma=None, *, normalized: bool = True):
        """Synthesise a face.

        Parameters
        ----------
        alpha : (<= k_s,) float64, optional
            Shape (identity) coefficients; missing trailing ones are 0. Default: the mean.
        beta : (<= k_c,) float64, optional
            Colour coefficients.
        gamma : (<= k_e,) float64, optional
            Expression coefficients (models with an expression part): the vertices get
            ``expression_mean + sum_j gamma_j E_j`` added (``gamma = 0``: the identity
            instance for mmbuild's models, whose expression mean is zero).
        normalized : bool
            Coefficients are in standard deviations (True) or in input units along the
            unit-norm components (False).

        Returns
        -------
        vertices : (n, 3) float64
        colors : (n, 3) float64 or None
            Not clipped to [0, 1]; None for a shape-only model.
        """
        a = self._coefficients(alpha, self.n_shape_components, self.shape_std, normalized, "alpha")
        verts = self.mean_shape + np.tensordot(a, self.shape_components, axes=1)
        if self.has_expression:
            g = self._coefficients(gamma, self.n_expression_components, self.expression_std, normalized, "gamma")
            verts = verts + self.expression_mean + np.tensordot(g, self.expression_components, axes=1)
        elif gamma is not None and np.asarray(gamma).size:
            raise InputError("gamma", "the model has no expression part")
        if not self.has_color:
            if beta is not None and np.asarray(beta).size:
                raise InputError("beta", "the model has no colour part")
            return verts, None
        b = self._coefficients(beta, self.n_color_components, self.color_std, normalized, "beta")
        colors = self.mean_color + np.tensordot(b, self.color_components, axes=1)
        return verts, colors

    def instance_mesh(self, alpha=None, beta=None, gamma=None, *, normalized: bool = True,
                      name: str = "instance") -> TexturedMesh:
        """:meth:`instance` as a :class:`TexturedMesh` (colours clipped to [0, 1], float32)."""
        v, c = self.instance(alpha, beta, gamma, normalized=normalized)
        vc = None if c is None else np.clip(c, 0.0, 1.0).astype(np.float32)
        lm = None if self.landmark_indices is None else v[self.landmark_indices]
        return TexturedMesh(vertices=v, faces=np.array(self.faces), vertex_colors=vc,
                            landmarks=lm, name=name, source="<model>")

    def sample(self, rng=None) -> Sample:
        """Draw a random face, ``alpha, beta ~ N(0, I)``.

        Parameters
        ----------
        rng : numpy.random.Generator or int or None

        Returns
        -------
        Sample
        """
        rng = np.random.default_rng(rng)
        alpha = rng.standard_normal(self.n_shape_components)
        beta = rng.standard_normal(self.n_color_components)
        v, c = self.instance(alpha, beta if self.has_color else None)
        return Sample(v, c, alpha, beta)

    # ---- analysis ---------------------------------------------------------------------
    @staticmethod
    def _solver(components: np.ndarray, variances: np.ndarray, present: np.ndarray, ridge: float,
                U: np.ndarray | None = None):
        """Least-squares solver for coefficients (unnormalised) over present vertices (``U``:
        the present part of the basis as ``(k, 3p)``, when the caller has it)."""
        k = components.shape[0]
        if U is None:
            U = np.take(components, np.flatnonzero(present), axis=1).reshape(k, -1)  # (k, 3p), contiguous
        if k == 0:
            return lambda d: np.zeros(0)
        full = bool(present.all())
        if full and ridge == 0.0:
            return lambda d: U @ d.reshape(-1)
        A = U @ U.T
        if ridge > 0:
            with np.errstate(divide="ignore"):
                A = A + ridge * np.diag(np.where(variances > 0, 1.0 / variances, 1e300))
        w, Q = np.linalg.eigh(A)
        inv = np.where(w > 1e-12 * max(w.max(), 1e-300), 1.0 / np.where(w > 0, w, 1.0), 0.0)
        if (inv == 0).any():
            log.warning("project: %d model directions are not observed by the present vertices; "
                        "their coefficients are set to 0", int((inv == 0).sum()))
        P = (Q * inv) @ Q.T @ U
        return lambda d: P @ d.reshape(-1)

    def _mask(self, mask) -> np.ndarray:
        """``mask`` checked as ``(n,) bool`` (None: every vertex)."""
        n = self.n_vertices
        p = np.ones(n, dtype=bool) if mask is None else np.asarray(mask)
        if p.shape != (n,) or p.dtype != bool:
            raise InputError("mask", f"must be boolean with shape ({n},), got {p.shape} {p.dtype}")
        return p

    def project(self, vertices: np.ndarray, *, mask: np.ndarray | None = None, align: bool = True,
                colors: np.ndarray | None = None, normalized: bool = True, ridge: float = 0.0,
                max_iter: int = 100, tol: float = 1e-12) -> Projection:
        """Model coefficients of a face in correspondence with the template.

        Solves ``min ||T(x)_p - mean_p - U_p c||^2 (+ ridge * sum_j c_j^2 / var_j)`` over the
        present vertices ``p``. With ``align`` the pose ``T`` (of the kind the model was
        built with, :attr:`alignment`) is estimated too, alternating Procrustes onto the
        current reconstruction (starting from the mean) with the linear solve, until the
        reconstruction changes by less than ``tol`` times the mean's RMS radius. With
        ``ridge = shape_noise_variance`` the solve is the PPCA posterior mean.

        Parameters
        ----------
        vertices : (n, 3) float64
        mask : (n,) bool, optional
            True where a vertex is present. Default: all.
        align : bool
            Estimate the pose; otherwise the vertices are taken to be in the model frame.
        colors : (n, 3) float64, optional
            Per-vertex RGB in [0, 1] to project on the colour model (same mask, no pose).
        normalized : bool
            Return coefficients in standard deviations (True) or input units (False).
        ridge : float
            Tikhonov weight (0: plain least squares).
        max_iter : int
            Maximum pose/shape alternations.
        tol : float

        Returns
        -------
        Projection
        """
        n = self.n_vertices
        v = np.asarray(vertices, dtype=np.float64)
        if v.shape != (n, 3):
            raise InputError("vertices", f"must have shape ({n}, 3), got {v.shape}")
        p = self._mask(mask)
        if p.sum() < 3:
            raise InputError("mask", f"needs at least 3 present vertices, got {int(p.sum())}")
        if not np.isfinite(v[p]).all():
            raise InputError("vertices", "present vertices contain NaN/inf")
        if not (np.isfinite(ridge) and ridge >= 0):
            raise InputError("ridge", f"must be finite and non-negative, got {ridge!r}")
        mean_p = self.mean_shape[p]
        # one contiguous (k, 3p) copy of the present part of the basis, for the solver and the
        # reconstruction at every alternation below
        U_p = (self.shape_components.reshape(self.n_shape_components, -1) if p.all() else
               np.take(self.shape_components, np.flatnonzero(p), axis=1).reshape(self.n_shape_components, -1))
        solve = self._solver(self.shape_components, self.shape_variances, p, ridge, U=U_p)

        def reconstruct(c):
            return mean_p + (c @ U_p).reshape(-1, 3)

        mode = self.alignment if align else "none"
        T = Similarity.identity()
        vp = v[p]
        if mode == "none":
            c = solve(vp - mean_p)
            recon = reconstruct(c)
        else:
            radius = float(np.sqrt(np.mean(np.sum((mean_p - mean_p.mean(0)) ** 2, axis=1)))) or 1.0
            recon = mean_p
            c = np.zeros(self.n_shape_components)
            for _ in range(max_iter):
                T = _umeyama(vp, recon, None, mode == "similarity")
                c = solve(T.apply(vp) - mean_p)
                new = reconstruct(c)
                change = float(np.sqrt(np.mean(np.sum((new - recon) ** 2, axis=1))))
                recon = new
                if change <= tol * radius:
                    break
            T = _umeyama(vp, recon, None, mode == "similarity")
        rms = float(np.sqrt(np.mean(np.sum((T.apply(vp) - recon) ** 2, axis=1))))
        alpha = c / np.where(self.shape_std > 0, self.shape_std, 1.0) if normalized else c
        beta = None
        if colors is not None:
            if not self.has_color:
                raise InputError("colors", "the model has no colour part")
            beta = self.project_colors(colors, mask=p, normalized=normalized, ridge=ridge)
        return Projection(alpha, beta, T, rms)

    def project_colors(self, colors: np.ndarray, *, mask: np.ndarray | None = None, normalized: bool = True,
                       ridge: float = 0.0) -> np.ndarray:
        """Colour coefficients of per-vertex colours in correspondence with the template.

        Parameters
        ----------
        colors : (n, 3) float64
            RGB in [0, 1].
        mask : (n,) bool, optional
            True where a colour is observed. Default: all.
        normalized : bool
            Coefficients in standard deviations (True) or colour units.
        ridge : float
            Tikhonov weight (``color_noise_variance``: the PPCA posterior mean).

        Returns
        -------
        (k_c,) float64
        """
        if not self.has_color:
            raise InputError("colors", "the model has no colour part")
        n = self.n_vertices
        col = np.asarray(colors, dtype=np.float64)
        if col.shape != (n, 3):
            raise InputError("colors", f"must have shape ({n}, 3), got {col.shape}")
        p = self._mask(mask)
        if not np.isfinite(col[p]).all():
            raise InputError("colors", "present vertices contain NaN/inf")
        if not (np.isfinite(ridge) and ridge >= 0):
            raise InputError("ridge", f"must be finite and non-negative, got {ridge!r}")
        b = self._solver(self.color_components, self.color_variances, p, ridge)(col[p] - self.mean_color[p])
        return b / np.where(self.color_std > 0, self.color_std, 1.0) if normalized else b


# --------------------------------------------------------------------------------------
# Building
# --------------------------------------------------------------------------------------

def _check_expression(mean, comps, var, n: int):
    """Validated expression part: ``(mean (n, 3) or None, comps (k, n, 3), var (k,))``."""
    if mean is None:
        if comps is not None and np.asarray(comps).size:
            raise InputError("expression_components", "given without expression_mean")
        return None, np.zeros((0, n, 3)), np.zeros(0)
    mean = np.asarray(mean, dtype=np.float64)
    if mean.shape != (n, 3):
        raise InputError("expression_mean", f"must have shape ({n}, 3), got {mean.shape}")
    comps = np.zeros((0, n, 3)) if comps is None else np.asarray(comps, dtype=np.float64)
    if comps.ndim != 3 or comps.shape[1:] != (n, 3):
        raise InputError("expression_components", f"must have shape (k, {n}, 3), got {comps.shape}")
    var = np.zeros(0) if var is None else np.asarray(var, dtype=np.float64)
    if var.shape != (comps.shape[0],):
        raise InputError("expression_variances", f"must have shape ({comps.shape[0]},), got {var.shape}")
    if not (np.isfinite(var).all() and (var >= 0).all()):
        raise InputError("expression_variances", "must be finite and non-negative")
    return mean, comps, var


def build_model(shapes: np.ndarray, colors: np.ndarray | None, faces: np.ndarray, *,
                mask: np.ndarray | None = None, gpa: str | None = "similarity",
                variance_fraction: float = 0.99, n_components: int | None = None,
                color_variance_fraction: float | None = None,
                color_n_components: int | None = None,
                landmark_indices: np.ndarray | None = None, impute_rank: int | None = None,
                max_iter: int = 200, tol: float = 1e-7, solver=None) -> Model:
    """Build a morphable model from registered meshes.

    Runs :func:`generalised_procrustes` on the shapes (unless ``gpa`` is None/"none"), then
    :func:`pca` on the aligned shapes and, if given, on the colours (not aligned), each
    flattened to ``(N, 3 n)`` xyz / rgb interleaved, with the vertex mask expanded to
    the three coordinates.

    Parameters
    ----------
    shapes : (N, n, 3) float64
        Vertex positions in correspondence with the template (millimetres).
    colors : (N, n, 3) float or None
        Per-vertex RGB in [0, 1]; None for a shape-only model.
    faces : (m, 3) int64
        Template triangles.
    mask : (N, n) bool, optional
        True where a vertex is present (applies to shape and colour). Missing values are
        ignored and may be NaN.
    gpa : {"similarity", "rigid", None}
        Alignment; None (or "none") when the shapes are already in a common frame.
    variance_fraction : float
        Fraction of the shape variance to keep (ignored if ``n_components`` is given).
    n_components : int, optional
        Number of shape components (and colour components unless ``color_n_components``).
    color_variance_fraction : float, optional
        Default: ``variance_fraction``.
    color_n_components : int, optional
        Default: ``n_components``.
    landmark_indices : (L,) int64, optional
        Template landmark vertex ids, stored in the model.
    impute_rank, max_iter, tol
        Imputation controls passed to :func:`pca`.
    solver : callable, optional
        Replaces :func:`mmbuild.model.pca.pca` (same arguments and result), e.g. a
        :class:`mmbuild.model.streamed.StreamedSolver` over blocks of scans on disk.

    Returns
    -------
    Model
    """
    X, M = _check_shapes_and_mask(shapes, mask)
    N, n, _ = X.shape
    if (~M.any(axis=0)).any():
        idx = np.flatnonzero(~M.any(axis=0))
        raise InputError("mask", f"{idx.size} vertices are missing from every shape "
                                 f"(first: vertex {int(idx[0])}); drop them from the template")
    mode = "none" if gpa is None else gpa
    if mode not in _ALIGNMENTS:
        raise InputError("gpa", f"must be 'similarity', 'rigid' or None, got {gpa!r}")
    faces_arr = np.asarray(faces)
    if faces_arr.ndim != 2 or faces_arr.shape[1] != 3 or not np.issubdtype(faces_arr.dtype, np.integer):
        raise InputError("faces", f"must be integer with shape (m, 3), "
                                  f"got {faces_arr.shape} {faces_arr.dtype}")
    if faces_arr.size and (faces_arr.min() < 0 or faces_arr.max() >= n):
        raise InputError("faces", f"index vertices outside 0..{n - 1} (shapes have {n} vertices)")
    C = None
    if colors is not None:
        C, _ = _check_shapes_and_mask(colors, M, name="colors")
        if C.shape != X.shape:
            raise InputError("colors", f"must have the shape of shapes {X.shape}, got {C.shape}")
        present = C[M]
        if present.size and (present.min() < -1e-3 or present.max() > 1 + 1e-3):
            log.warning("build_model: colours range over [%.3g, %.3g], expected [0, 1]",
                        float(present.min()), float(present.max()))

    if mode == "none":
        aligned = X
    else:
        aligned = generalised_procrustes(X, mode=mode, mask=M).aligned
    D_mask = None if M.all() else np.repeat(M, 3, axis=1)
    data = np.where(M[..., None], aligned, 0.0).reshape(N, 3 * n)
    solve = solver or pca
    shape_pca = solve(data, mask=D_mask, n_components=n_components,
                    variance_fraction=variance_fraction, impute_rank=impute_rank,
                    max_iter=max_iter, tol=tol)
    log.info("build_model: shape model with %d components (%.2f%% of variance) from %d shapes",
             shape_pca.n_components, 100 * float(shape_pca.explained_variance_ratio.sum()), N)
    kwargs = {}
    if C is not None:
        cdata = np.where(M[..., None], C, 0.0).reshape(N, 3 * n)
        color_pca = solve(cdata, mask=D_mask,
                        n_components=n_components if color_n_components is None else color_n_components,
                        variance_fraction=(variance_fraction if color_variance_fraction is None
                                           else color_variance_fraction),
                        impute_rank=impute_rank, max_iter=max_iter, tol=tol)
        log.info("build_model: colour model with %d components", color_pca.n_components)
        kwargs = dict(mean_color=color_pca.mean.reshape(n, 3),
                      color_components=color_pca.components.reshape(-1, n, 3),
                      color_variances=color_pca.variances,
                      color_noise_variance=color_pca.noise_variance)
    return Model(mean_shape=shape_pca.mean.reshape(n, 3),
                 shape_components=shape_pca.components.reshape(-1, n, 3),
                 shape_variances=shape_pca.variances,
                 shape_noise_variance=shape_pca.noise_variance,
                 faces=faces_arr.astype(np.int64),
                 landmark_indices=landmark_indices,
                 alignment=mode,
                 **kwargs)


def add_expression_model(model: Model, shapes: np.ndarray, neutral_of, *, mask: np.ndarray | None = None,
                         variance_fraction: float = 0.99, n_components: int | None = None) -> Model:
    """The model with an expression part: PCA of each expression scan's offset from its
    subject's neutral scan (the Basel Face Model 2017 layout).

    Each scan is aligned to the identity model (:meth:`Model.project` with its alignment);
    the offsets ``aligned(expression) - aligned(neutral)`` (on vertices present in both) are
    analysed about zero (:func:`mmbuild.model.pca.pca` with ``center=False``), so the
    expression mean is zero and ``gamma = 0`` gives the identity instance.

    Parameters
    ----------
    model : Model
        The identity model (built from the neutral scans).
    shapes : (N, n, 3) float64
        Registered scans (any frame).
    neutral_of : (N,) int
        For each scan, the index in ``shapes`` of its subject's neutral scan, or -1 (a neutral
        scan, or a subject without one).
    mask : (N, n) bool, optional
        Present vertices.
    variance_fraction, n_components
        As :func:`build_model`.

    Returns
    -------
    Model
        ``model`` with ``expression_mean`` (zeros), ``expression_components``,
        ``expression_variances`` and ``expression_noise_variance``.

    Raises
    ------
    InputError
        Without any expression scan whose neutral is given, or on bad shapes.
    """
    import dataclasses

    X, M = _check_shapes_and_mask(shapes, mask)
    N, n, _ = X.shape
    if n != model.n_vertices:
        raise InputError("shapes", f"must have the model's {model.n_vertices} vertices, got {n}")
    nb = np.asarray(neutral_of)
    if nb.shape != (N,) or not np.issubdtype(nb.dtype, np.integer) or (nb >= N).any() or (nb < -1).any():
        raise InputError("neutral_of", f"must be ({N},) integers in -1..{N - 1}, got {nb.shape} {nb.dtype}")
    pairs = [(i, int(j)) for i, j in enumerate(nb) if j >= 0 and j != i]
    if not pairs:
        raise InputError("neutral_of", "no expression scan has a neutral scan of its subject")

    def aligned(i):
        T = model.project(np.nan_to_num(X[i]), mask=M[i], align=True).to_model
        return T.apply(X[i])

    cache = {}
    offsets = np.zeros((len(pairs), n, 3))
    present = np.zeros((len(pairs), n), bool)
    for r, (i, j) in enumerate(pairs):
        for k in (i, j):
            if k not in cache:
                cache[k] = aligned(k)
        present[r] = M[i] & M[j]
        offsets[r] = np.where(present[r][:, None], cache[i] - cache[j], 0.0)
    keep = present.any(axis=0)
    if not keep.all():  # a vertex no pair covers has no expression offset: zero there
        log.warning("add_expression_model: %d vertices are in no expression/neutral pair", int((~keep).sum()))
        offsets[:, ~keep] = 0.0
        present[:, ~keep] = True
    D_mask = None if present.all() else np.repeat(present, 3, axis=1)
    res = pca(offsets.reshape(len(pairs), 3 * n), mask=D_mask, n_components=n_components,
              variance_fraction=variance_fraction, center=False)
    log.info("add_expression_model: %d expression components from %d expression scans",
             res.n_components, len(pairs))
    return dataclasses.replace(model, expression_mean=np.zeros((n, 3)),
                               expression_components=res.components.reshape(-1, n, 3),
                               expression_variances=res.variances,
                               expression_noise_variance=res.noise_variance)
