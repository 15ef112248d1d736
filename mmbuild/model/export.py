"""Writing and reading morphable models: statismo / Basel Face Model HDF5, npz, PLY.

HDF5 layout (:func:`save_statismo`)
-----------------------------------
The file follows the Basel Face Model 2017 layout as written by scalismo-faces
(``MoMoIO``), where each part is a statismo 0.9 model::

    /version/majorVersion, minorVersion           int32 scalars 0, 9
    /catalog/MorphableModel/{modelType="CUSTOM_MODEL", modelPath="/"}
    /catalog/MorphableModel.shape/{modelType="POLYGON_MESH_MODEL", modelPath="/shape"}
    /catalog/MorphableModel.color/{modelType="POLYGON_MESH_DATA_MODEL", modelPath="/color"}
    /shape  and  /color, each:
        version/majorVersion, minorVersion        int32 scalars 0, 9
        model/mean           float32 [3n]         xyz (rgb) interleaved per vertex
        model/pcaBasis       float32 [3n, k]      orthonormal columns (statismo >= 0.9)
        model/pcaVariance    float32 [k]
        model/noiseVariance  float32 scalar
        representer          group, attributes name ("gravis::MeshShapeRepresenter" /
                             "gravis::MeshColorRepresenter") and datasetType ("POLYGON_MESH")
        representer/points   float32 [3, n]       the reference mesh (the mean shape)
        representer/cells    int32 [3, m]         triangles
        representer/colorspace  "RGB"             (colour part only)
        modelinfo/build-time, modelinfo/scores (1 x 1 zero: "no scores", as statismo writes),
        modelinfo/modelBuilder-0/{builderName, buildTime, dataInfo/, parameters/}
    /metadata/landmarks/json                      scalismo landmark JSON (if landmarks)
    /metadata/mmbuild/...                         landmark vertex ids, alignment, user metadata

Strings are scalar, fixed-length, null-terminated ASCII/UTF-8 datasets (statismo's
``writeString``). Colours are RGB in [0, 1] (as in the BFM). A shape-only model has no
``/color`` group (BFM readers such as scalismo-faces require one).

Every writer writes to a temporary file in the target folder and renames it into place,
so a failed write never leaves a partial file.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import h5py
import numpy as np

from mmbuild import __version__
from mmbuild.errors import InputError
from mmbuild.io.files import atomic_path
from mmbuild.model.model import Model

__all__ = [
    "save_statismo",
    "load_statismo",
    "save_model_npz",
    "load_model_npz",
    "save_component_meshes",
    "write_ply",
    "save_eos",
]

log = logging.getLogger(__name__)

STATISMO_VERSION = (0, 9)
_SHAPE_REPRESENTER = "gravis::MeshShapeRepresenter"
_COLOR_REPRESENTER = "gravis::MeshColorRepresenter"
_NPZ_FORMAT = "mmbuild-model"
_NPZ_VERSION = 1


# --------------------------------------------------------------------------------------
# HDF5 helpers (statismo conventions)
# --------------------------------------------------------------------------------------

def _string_type(data: bytes):
    tid = h5py.h5t.C_S1.copy()
    tid.set_size(len(data) + 1)  # + 1 for the terminating zero, as statismo writes
    tid.set_strpad(h5py.h5t.STR_NULLTERM)
    try:
        data.decode("ascii")
    except UnicodeDecodeError:
        tid.set_cset(h5py.h5t.CSET_UTF8)
    return tid


def _write_string(group: h5py.Group, name: str, text: str) -> None:
    data = str(text).encode("utf-8")
    tid = _string_type(data)
    dsid = h5py.h5d.create(group.id, name.encode("utf-8"), tid, h5py.h5s.create(h5py.h5s.SCALAR))
    dsid.write(h5py.h5s.ALL, h5py.h5s.ALL, np.array(data, dtype=f"S{len(data) + 1}"))


def _write_string_attribute(obj, name: str, text: str) -> None:
    data = str(text).encode("utf-8")
    tid = _string_type(data)
    aid = h5py.h5a.create(obj.id, name.encode("utf-8"), tid, h5py.h5s.create(h5py.h5s.SCALAR))
    aid.write(np.array(data, dtype=f"S{len(data) + 1}"))


def _decode(value) -> str:
    if isinstance(value, np.ndarray):
        value = value[()] if value.shape == () else value.ravel()[0]
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value).rstrip(b"\x00").decode("utf-8")
    return str(value)


def _write_int(group: h5py.Group, name: str, value: int) -> None:
    group.create_dataset(name, data=np.int32(value))


def _write_part(group: h5py.Group, *, mean, basis, variances, noise, points, cells,
                representer: str, builder_parameters: dict, data_info: dict, build_time: str,
                colorspace: str | None) -> None:
    version = group.create_group("version")
    _write_int(version, "majorVersion", STATISMO_VERSION[0])
    _write_int(version, "minorVersion", STATISMO_VERSION[1])

    m = group.create_group("model")
    m.create_dataset("mean", data=np.asarray(mean, dtype=np.float32))
    m.create_dataset("pcaBasis", data=np.asarray(basis, dtype=np.float32))
    m.create_dataset("pcaVariance", data=np.asarray(variances, dtype=np.float32))
    m.create_dataset("noiseVariance", data=np.float32(noise))

    rep = group.create_group("representer")
    _write_string_attribute(rep, "name", representer)
    _write_string_attribute(rep, "datasetType", "POLYGON_MESH")
    rep.create_dataset("points", data=np.ascontiguousarray(np.asarray(points, dtype=np.float32).T))
    rep.create_dataset("cells", data=np.ascontiguousarray(np.asarray(cells, dtype=np.int32).T))
    if colorspace is not None:
        _write_string(rep, "colorspace", colorspace)

    info = group.create_group("modelinfo")
    _write_string(info, "build-time", build_time)
    info.create_dataset("scores", data=np.zeros((1, 1), dtype=np.float32))
    builder = info.create_group("modelBuilder-0")
    _write_string(builder, "builderName", "mmbuild.model.model.build_model")
    _write_string(builder, "buildTime", build_time)
    di = builder.create_group("dataInfo")
    for key, value in data_info.items():
        _write_string(di, key, value)
    params = builder.create_group("parameters")
    for key, value in builder_parameters.items():
        _write_string(params, key, value)


def _check_metadata(metadata) -> dict:
    if metadata is None:
        return {}
    if not hasattr(metadata, "items"):
        raise InputError("metadata", f"must be a mapping of str to str, got {type(metadata).__name__}")
    out = {}
    for key, value in metadata.items():
        key = str(key)
        if not key or "/" in key or key in (".", ".."):
            raise InputError("metadata", f"key {key!r} is not a valid HDF5 name (empty, '/', '.' or '..')")
        out[key] = str(value)
    return out


def save_statismo(path, model: Model, *, metadata: dict | None = None) -> Path:
    """Write a model as a Basel-Face-Model-style statismo HDF5 file (layout: module docstring).

    Parameters
    ----------
    path : str or path-like
        Target file (conventionally ``.h5``); replaced atomically if it exists.
    model : Model
    metadata : mapping of str to str, optional
        Free-form provenance (data set, scan count, ...), stored in each part's
        ``modelinfo/modelBuilder-0/dataInfo`` and under ``/metadata/mmbuild/info``.

    Returns
    -------
    pathlib.Path
        The written file.

    Raises
    ------
    InputError
        If the folder does not exist, the target cannot be replaced, or metadata keys are
        not valid HDF5 names.
    """
    if not isinstance(model, Model):
        raise InputError("model", f"must be an mmbuild.model.model.Model, got {type(model).__name__}")
    info = _check_metadata(metadata)
    path = Path(path)
    n = model.n_vertices
    build_time = time.asctime()

    def params(part_noise, k):
        return {"mmbuildVersion": __version__, "alignment": model.alignment,
                "numberOfComponents": str(k), "noiseVariance": repr(float(part_noise))}

    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w-") as f:
            version = f.create_group("version")
            _write_int(version, "majorVersion", STATISMO_VERSION[0])
            _write_int(version, "minorVersion", STATISMO_VERSION[1])

            catalog = f.create_group("catalog")
            for entry, kind, where in (("MorphableModel", "CUSTOM_MODEL", "/"),
                                       ("MorphableModel.shape", "POLYGON_MESH_MODEL", "/shape"),
                                       ("MorphableModel.color", "POLYGON_MESH_DATA_MODEL", "/color"),
                                       ("MorphableModel.expression", "POLYGON_MESH_MODEL", "/expression")):
                if (entry.endswith("color") and not model.has_color) or \
                        (entry.endswith("expression") and not model.has_expression):
                    continue
                g = catalog.create_group(entry)
                _write_string(g, "modelType", kind)
                _write_string(g, "modelPath", where)

            # (group, mean, components, variances, noise, representer, colour space); the
            # expression part is the Basel Face Model 2017 layout: offsets added to the shape
            parts = [("shape", model.mean_shape, model.shape_components, model.shape_variances,
                      model.shape_noise_variance, _SHAPE_REPRESENTER, None)]
            if model.has_color:
                parts.append(("color", model.mean_color, model.color_components, model.color_variances,
                              model.color_noise_variance, _COLOR_REPRESENTER, "RGB"))
            if model.has_expression:
                parts.append(("expression", model.expression_mean, model.expression_components,
                              model.expression_variances, model.expression_noise_variance, _SHAPE_REPRESENTER,
                              None))
            for name, mean, comps, var, noise, representer, colorspace in parts:
                k = comps.shape[0]
                _write_part(f.create_group(name), mean=mean.reshape(3 * n), basis=comps.reshape(k, 3 * n).T,
                            variances=var, noise=noise, points=model.mean_shape, cells=model.faces,
                            representer=representer, builder_parameters=params(noise, k),
                            data_info=info, build_time=build_time, colorspace=colorspace)

            meta = f.create_group("metadata")
            ours = meta.create_group("mmbuild")
            _write_string(ours, "alignment", model.alignment)
            _write_string(ours, "mmbuildVersion", __version__)
            info_group = ours.create_group("info")
            for key, value in info.items():
                _write_string(info_group, key, value)
            if model.landmark_indices is not None:
                ours.create_dataset("landmark_indices", data=np.asarray(model.landmark_indices, np.int64))
                landmarks = meta.create_group("landmarks")
                pts = model.mean_shape[model.landmark_indices]
                entries = [{"id": f"landmark-{i:02d}", "coordinates": [float(c) for c in p]}
                           for i, p in enumerate(pts)]
                _write_string(landmarks, "json", json.dumps(entries))
    log.info("save_statismo: wrote %s (%d vertices, %d shape / %d colour / %d expression components)",
             path, n, model.n_shape_components, model.n_color_components, model.n_expression_components)
    return path


def _read_part(path: Path, f: h5py.File, group: h5py.Group, label: str):
    """Read one statismo model; returns ``(mean, basis (3n, k), variances, noise, points, cells)``."""
    where = group.name.rstrip("/")

    def need(name):
        if name not in group:
            raise InputError(path, f"not a statismo model: missing {where}/{name}")
        return group[name]

    if "version" in group:
        vgroup = group["version"]
    elif "version" in f:
        vgroup = f["version"]
    else:
        vgroup = None
    if vgroup is None:
        log.warning("%s: no version group for %s; assuming statismo 0.8 as statismo does", path, label)
        major, minor = 0, 8
    else:
        try:
            major, minor = int(vgroup["majorVersion"][()]), int(vgroup["minorVersion"][()])
        except KeyError:
            raise InputError(path, f"{vgroup.name} lacks majorVersion/minorVersion") from None
    if (major, minor) not in ((0, 8), (0, 9)):
        raise InputError(path, f"unsupported statismo version {major}.{minor} in {where or '/'} "
                               "(mmbuild reads 0.8 and 0.9)")
    mean = np.asarray(need("model/mean")[()], dtype=np.float64).ravel()
    basis = np.asarray(need("model/pcaBasis")[()], dtype=np.float64)
    variances = np.asarray(need("model/pcaVariance")[()], dtype=np.float64).ravel()
    noise_ds = need("model/noiseVariance")[()]
    noise = float(np.asarray(noise_ds, dtype=np.float64).ravel()[0])
    points = np.asarray(need("representer/points")[()], dtype=np.float64)
    cells = np.asarray(need("representer/cells")[()])
    if points.ndim != 2 or points.shape[0] != 3:
        raise InputError(path, f"{where}/representer/points must have shape [3, n], got {points.shape}")
    n = points.shape[1]
    if cells.ndim != 2 or cells.shape[0] != 3 or not np.issubdtype(cells.dtype, np.integer):
        raise InputError(path, f"{where}/representer/cells must be integer triangles [3, m], "
                               f"got {cells.shape} {cells.dtype}")
    if mean.shape != (3 * n,):
        raise InputError(path, f"{where}/model/mean has {mean.size} values, expected 3 x {n} points")
    if basis.ndim != 2 or basis.shape[0] != 3 * n or basis.shape[1] != variances.size:
        raise InputError(path, f"{where}/model/pcaBasis has shape {basis.shape}, expected "
                               f"[{3 * n}, {variances.size}]")
    if (major, minor) == (0, 8):  # statismo 0.8 stored U * sqrt(variance)
        std = np.sqrt(np.clip(variances, 0.0, None))
        basis = basis / np.where(std > 0, std, 1.0)
    return mean, basis, variances, noise, points.T, cells.T.astype(np.int64)


def load_statismo(path) -> Model:
    """Read a model written by :func:`save_statismo`, a Basel Face Model file, or a plain
    statismo shape model (``/model`` and ``/representer`` at the root).

    Values come back at float32 precision (as stored). An ``/expression`` part (Basel Face
    Model 2017) becomes the model's expression part. Landmark vertex ids and the alignment mode are read from ``/metadata/mmbuild``
    when present (otherwise: no landmarks, alignment "similarity").

    Parameters
    ----------
    path : str or path-like

    Returns
    -------
    Model

    Raises
    ------
    InputError
        Naming the file, if it is missing, not HDF5, lacks a required group or dataset, or
        has an unsupported statismo version.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise InputError(path, f"not a readable HDF5 file ({e})") from None
    with f:
        if "shape" in f:
            shape_group = f["shape"]
        elif "model" in f and "representer" in f:
            shape_group = f
        else:
            raise InputError(path, "no statismo model: expected a /shape group (Basel Face Model "
                                   "layout) or /model and /representer at the root")
        mean, basis, var, noise, points, cells = _read_part(path, f, shape_group, "shape")
        n = points.shape[0]
        kwargs = {}
        if "color" in f and shape_group is not f:
            cmean, cbasis, cvar, cnoise, cpoints, _ = _read_part(path, f, f["color"], "color")
            if cpoints.shape[0] != n:
                raise InputError(path, f"/color has {cpoints.shape[0]} points but /shape has {n}")
            kwargs = dict(mean_color=cmean.reshape(n, 3),
                          color_components=cbasis.T.reshape(-1, n, 3),
                          color_variances=cvar, color_noise_variance=cnoise)
        if "expression" in f and shape_group is not f:
            emean, ebasis, evar, enoise, epoints, _ = _read_part(path, f, f["expression"], "expression")
            if epoints.shape[0] != n:
                raise InputError(path, f"/expression has {epoints.shape[0]} points but /shape has {n}")
            kwargs.update(expression_mean=emean.reshape(n, 3), expression_components=ebasis.T.reshape(-1, n, 3),
                          expression_variances=evar, expression_noise_variance=enoise)
        landmarks, alignment = None, "similarity"
        ours = f.get("metadata/mmbuild")
        if ours is not None:
            if "landmark_indices" in ours:
                landmarks = np.asarray(ours["landmark_indices"][()], dtype=np.int64)
            if "alignment" in ours:
                alignment = _decode(ours["alignment"][()])
    try:
        return Model(mean_shape=mean.reshape(n, 3), shape_components=basis.T.reshape(-1, n, 3),
                     shape_variances=var, shape_noise_variance=noise, faces=cells,
                     landmark_indices=landmarks, alignment=alignment, **kwargs)
    except InputError as e:
        raise InputError(path, f"inconsistent model: {e}") from None


# --------------------------------------------------------------------------------------
# npz
# --------------------------------------------------------------------------------------

def save_model_npz(path, model: Model) -> Path:
    """Write a model losslessly (float64) as an uncompressed ``.npz`` (atomic).

    Parameters
    ----------
    path : str or path-like
        Written exactly as given (no ``.npz`` is appended).
    model : Model

    Returns
    -------
    pathlib.Path
    """
    if not isinstance(model, Model):
        raise InputError("model", f"must be an mmbuild.model.model.Model, got {type(model).__name__}")
    path = Path(path)
    n = model.n_vertices
    arrays = dict(
        format=np.array(_NPZ_FORMAT), format_version=np.array(_NPZ_VERSION),
        mean_shape=model.mean_shape, shape_components=model.shape_components,
        shape_variances=model.shape_variances,
        shape_noise_variance=np.array(model.shape_noise_variance),
        faces=model.faces, has_color=np.array(model.has_color),
        mean_color=model.mean_color if model.has_color else np.zeros((0, 3)),
        color_components=model.color_components, color_variances=model.color_variances,
        color_noise_variance=np.array(model.color_noise_variance),
        has_landmarks=np.array(model.landmark_indices is not None),
        landmark_indices=(model.landmark_indices if model.landmark_indices is not None
                          else np.zeros(0, np.int64)),
        alignment=np.array(model.alignment),
        has_expression=np.array(model.has_expression),
        expression_mean=model.expression_mean if model.has_expression else np.zeros((0, 3)),
        expression_components=model.expression_components, expression_variances=model.expression_variances,
        expression_noise_variance=np.array(model.expression_noise_variance),
    )
    with atomic_path(path) as tmp:
        with open(tmp, "xb") as fh:
            np.savez(fh, **arrays)
    log.info("save_model_npz: wrote %s (%d vertices)", path, n)
    return path


def load_model_npz(path) -> Model:
    """Read a model written by :func:`save_model_npz` (never unpickles).

    Raises
    ------
    InputError
        Naming the file, if it is missing, not an npz, or not an mmbuild model.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(path, f"not a readable .npz file ({e})") from None
    with data:
        if "format" not in data.files or str(data["format"][()]) != _NPZ_FORMAT:
            raise InputError(path, "not an mmbuild model file (no 'format' = 'mmbuild-model' entry)")
        version = int(data["format_version"][()])
        if version != _NPZ_VERSION:
            raise InputError(path, f"unsupported mmbuild model format version {version} "
                                   f"(this mmbuild reads {_NPZ_VERSION})")
        try:
            has_color = bool(data["has_color"][()])
            kwargs = dict(
                mean_shape=data["mean_shape"], shape_components=data["shape_components"],
                shape_variances=data["shape_variances"],
                shape_noise_variance=float(data["shape_noise_variance"][()]),
                faces=data["faces"],
                mean_color=data["mean_color"] if has_color else None,
                color_components=data["color_components"] if has_color else None,
                color_variances=data["color_variances"] if has_color else None,
                color_noise_variance=float(data["color_noise_variance"][()]),
                landmark_indices=data["landmark_indices"] if bool(data["has_landmarks"][()]) else None,
                alignment=str(data["alignment"][()]),
            )
            if "has_expression" in data.files and bool(data["has_expression"][()]):
                kwargs.update(expression_mean=data["expression_mean"],
                              expression_components=data["expression_components"],
                              expression_variances=data["expression_variances"],
                              expression_noise_variance=float(data["expression_noise_variance"][()]))
        except KeyError as e:
            raise InputError(path, f"missing entry {e.args[0]!r}") from None
    try:
        return Model(**kwargs)
    except InputError as e:
        raise InputError(path, f"inconsistent model: {e}") from None


# --------------------------------------------------------------------------------------
# PLY
# --------------------------------------------------------------------------------------

def write_ply(path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> Path:
    """Write a binary PLY triangle mesh atomically (:func:`mmbuild.io.save_mesh_ply`).

    Parameters
    ----------
    path : str or path-like
    vertices : (n, 3) float
    faces : (m, 3) int
    colors : (n, 3) float in [0, 1], optional
        NaN and out-of-range values are clipped, stored as ``uchar red, green, blue``.

    Returns
    -------
    pathlib.Path
    """
    from mmbuild.io import save_mesh_ply

    c = None if colors is None else np.clip(np.nan_to_num(np.asarray(colors, dtype=np.float64)), 0.0, 1.0)
    return Path(save_mesh_ply(path, vertices, faces, colors=c))


def save_component_meshes(folder, model: Model, *, n_components: int = 3,
                          sigma: float = 3.0) -> list[Path]:
    """Write PLY meshes of the mean and of ``mean +/- sigma`` standard deviations along the
    first principal components, for inspection in any mesh viewer.

    Files (in ``folder``, created if missing): ``mean.ply``; for ``j = 1..n_components``
    ``shape_pc{j}_plus{sigma}sd.ply`` / ``shape_pc{j}_minus{sigma}sd.ply`` (geometry varies,
    mean colour) and, with a colour model, ``color_pc{j}_...`` (mean geometry, colour
    varies, clipped to [0, 1]). Components beyond the model's are skipped.

    Parameters
    ----------
    folder : str or path-like
    model : Model
    n_components : int
    sigma : float
        Offset in standard deviations.

    Returns
    -------
    list of pathlib.Path
        The files written, in the order above.
    """
    if not isinstance(model, Model):
        raise InputError("model", f"must be an mmbuild.model.model.Model, got {type(model).__name__}")
    if int(n_components) != n_components or n_components < 0:
        raise InputError("n_components", f"must be a non-negative integer, got {n_components!r}")
    if not np.isfinite(sigma) or sigma <= 0:
        raise InputError("sigma", f"must be a positive number, got {sigma!r}")
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(folder, f"cannot create the output folder: {e.strerror or e}") from None
    tag = f"{sigma:g}".replace(".", "p")
    written = [write_ply(folder / "mean.ply", model.mean_shape, model.faces, model.mean_color)]
    for part, count in (("shape", model.n_shape_components), ("color", model.n_color_components)):
        for j in range(min(int(n_components), count)):
            for sign, word in ((1.0, "plus"), (-1.0, "minus")):
                coef = np.zeros(j + 1)
                coef[j] = sign * sigma
                v, c = (model.instance(coef) if part == "shape"
                        else model.instance(None, coef))
                written.append(write_ply(folder / f"{part}_pc{j + 1}_{word}{tag}sd.ply",
                                         v, model.faces, c))
    log.info("save_component_meshes: wrote %d meshes to %s", len(written), folder)
    return written


# --------------------------------------------------------------------------------------
# eos (https://github.com/patrikhuber/eos), through eos-py
# --------------------------------------------------------------------------------------

EOS_MAPPING_FILE = "ibug_to_mmbuild.txt"


def save_eos(folder, model: Model, *, landmark_indices: np.ndarray | None = None,
             texture_coordinates: np.ndarray | None = None) -> dict:
    """Write a model that ``eos.morphablemodel.load_model`` reads, with its landmark mapping.

    Files in ``folder``: ``model.bin`` (eos's cereal format, written by eos-py itself) and
    ``ibug_to_mmbuild.txt``, the ``eos.core.LandmarkMapper`` file from the 68 iBUG landmark
    ids to the model's landmark names (``lm01`` ... ``lm68``, stored in the model as vertex
    definitions: eos reads a bare number there as a vertex index, so names are used). eos's
    fitting needs an expression model; a model without one gets a single all-zero
    blendshape named ``neutral`` (its coefficient stays 0 and changes nothing).

    Parameters
    ----------
    folder : path-like
        Created if missing.
    model : Model
    landmark_indices : (L,) int64, optional
        Template landmark vertices (default ``model.landmark_indices``).
    texture_coordinates : (n, 2) float64, optional
        Per-vertex UVs in [0, 1], origin at the top-left (eos's convention).

    Returns
    -------
    dict
        ``{"model": Path, "mapping": Path}``.

    Raises
    ------
    InputError
        eos-py is not installed (``pip install eos-py``), or the landmarks are missing.
    """
    try:
        import eos
    except ImportError:
        raise InputError("eos", "the eos export needs eos-py: pip install eos-py") from None
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    lm = model.landmark_indices if landmark_indices is None else np.asarray(landmark_indices, dtype=np.int64)
    if lm is None or len(lm) == 0:
        raise InputError("landmark_indices", "the model has no landmark vertices to map the iBUG points to")
    n = model.n_vertices
    tris = np.asarray(model.faces, dtype=np.int64).tolist()

    def pca(mean, comps, var):
        basis = np.asarray(comps, dtype=np.float64).reshape(len(comps), -1).T
        return eos.morphablemodel.PcaModel(np.asarray(mean, np.float32).reshape(-1), basis.astype(np.float32),
                                           np.asarray(var, np.float32), tris)

    shape = pca(model.mean_shape, model.shape_components, model.shape_variances)
    if model.has_color:
        color = pca(model.mean_color, model.color_components, model.color_variances)
    else:
        color = eos.morphablemodel.PcaModel()
    neutral = eos.morphablemodel.Blendshape()
    neutral.name = "neutral"
    neutral.deformation = np.zeros(3 * n, np.float32)
    defs = {f"lm{i + 1:02d}": int(v) for i, v in enumerate(lm)}
    kw = {"vertex_definitions": defs}
    if texture_coordinates is not None:
        uv = np.asarray(texture_coordinates, dtype=np.float64)
        if uv.shape != (n, 2):
            raise InputError("texture_coordinates", f"must have shape ({n}, 2), got {uv.shape}")
        kw["texture_coordinates"] = uv.tolist()
    mm = eos.morphablemodel.MorphableModel(shape, [neutral], color, **kw)
    path = folder / "model.bin"
    with atomic_path(path) as tmp:
        eos.morphablemodel.save_model(mm, str(tmp))
    mapping = folder / EOS_MAPPING_FILE
    text = ("# mmbuild: the 68 iBUG / Multi-PIE landmark ids (lhs) to this model's landmark names (rhs)\n"
            "[landmark_mappings]\n" + "".join(f'{i + 1} = "lm{i + 1:02d}"\n' for i in range(len(lm))))
    with atomic_path(mapping) as tmp:
        tmp.write_text(text)
    log.info("eos model (%d shape, %d colour components) -> %s", model.n_shape_components,
             model.n_color_components, path)
    return {"model": path, "mapping": mapping}
