"""The semantic Gaussian map as a standard 3D Gaussian Splatting PLY, readable by splat viewers.

A 3DGS PLY has one ``vertex`` element per Gaussian with the fields of the reference implementation
(Kerbl et al. 2023, ``GaussianModel.save_ply``): position ``x y z``, normals ``nx ny nz`` (zero, unused),
the degree-0 spherical-harmonic colour ``f_dc_0..2``, ``opacity`` as a logit, ``scale_0..2`` as the log of
the standard deviations along the principal axes and ``rot_0..3`` the unit quaternion (w, x, y, z) of those
axes, so that ``Sigma = R diag(exp(scale))^2 R^T``. Viewers that know these names (SuperSplat, the INRIA
SIBR viewer, antimatter15/splat) show the map with each Gaussian in its class colour; the higher-order SH
coefficients ``f_rest_*`` are left out by default (degree 0: the map has no view-dependent colour;
``sh_degree=3`` writes them as zeros for loaders that need them).

The map's own semantics ride along as extra properties that viewers ignore: ``sem_background``,
``sem_fruit``, ``sem_flexible``, ``sem_rigid`` (the soft class probabilities), ``class_id`` (their argmax)
and ``hits`` (how often the Gaussian was observed). :func:`read_ply` turns such a file back into a map
TensorDict (mean, cov, sem, opacity, hits, valid).

plyfile (a registry package) does the PLY encoding; only the field layout is written here.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from pushavoid_trl.conventions.classes import NAMES, NUM_CLASSES

__all__ = ["CLASS_RGB", "SH_C0", "export_ply", "read_ply", "valid_gaussians"]

SH_C0 = 0.28209479177387814  # Y_0^0: a viewer shows colour 0.5 + SH_C0 * f_dc
# Class colours (background, fruit, flexible, rigid), RGB in [0, 1]; fruit/flexible/rigid are the video's.
CLASS_RGB = np.array([[0.55, 0.55, 0.55], [0.90, 0.15, 0.10], [0.20, 0.75, 0.20], [0.45, 0.35, 0.25]])
OPACITY_EPS = 1e-6  # opacity is clipped to [eps, 1 - eps] before the logit: the map's opacity 1.0 is finite
_SEM_FIELDS = tuple(f"sem_{n}" for n in NAMES)
_STANDARD = ("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3")


def _map_arrays(map_td: TensorDictBase) -> dict[str, np.ndarray]:
    """The valid Gaussians of an unbatched map (or of a root tensordict holding one under ``gaussians``)."""
    if not isinstance(map_td, TensorDictBase):
        raise TypeError(f"export_ply: map_td must be a TensorDict, got {type(map_td).__name__}")
    if "gaussians" in map_td.keys():
        map_td = map_td.get("gaussians")
    missing = [k for k in ("mean", "cov", "sem") if k not in map_td.keys()]
    if missing:
        raise KeyError(f"export_ply: the map lacks {missing} (has {sorted(map_td.keys())})")
    mean = map_td.get("mean").detach().cpu().double().numpy()
    if mean.ndim != 2 or mean.shape[-1] != 3:
        raise ValueError(f"export_ply: map 'mean' must be (N, 3) (one unbatched map), got {tuple(mean.shape)}")
    n = mean.shape[0]
    cov = map_td.get("cov").detach().cpu().double().numpy()
    sem = map_td.get("sem").detach().cpu().double().numpy()
    if cov.shape != (n, 3, 3):
        raise ValueError(f"export_ply: map 'cov' must be ({n}, 3, 3), got {tuple(cov.shape)}")
    if sem.shape != (n, NUM_CLASSES):
        raise ValueError(f"export_ply: map 'sem' must be ({n}, {NUM_CLASSES}), got {tuple(sem.shape)}")
    get = lambda k, default: (map_td.get(k).detach().cpu().numpy().reshape(n)  # noqa: E731
                              if k in map_td.keys() else default)
    valid = get("valid", np.ones(n, bool)).astype(bool)
    opacity = get("opacity", np.ones(n)).astype(np.float64)
    hits = get("hits", np.zeros(n, np.int64)).astype(np.int64)
    out = {"mean": mean, "cov": cov, "sem": sem, "opacity": opacity, "hits": hits}
    out = {k: v[valid] for k, v in out.items()}
    out["index"] = np.flatnonzero(valid)  # slot numbers, for error messages
    for k in ("mean", "cov", "sem", "opacity"):
        bad = ~np.isfinite(out[k]).reshape(len(out[k]), int(np.prod(out[k].shape[1:]))).all(-1)
        if bad.any():
            raise ValueError(f"export_ply: map '{k}' is not finite at Gaussian slot(s) {out['index'][bad][:5].tolist()}")
    return out


def valid_gaussians(map_td: TensorDictBase) -> TensorDict:
    """The valid Gaussians of one unbatched map as a compact ``(n,)`` TensorDict (mean, cov, sem, opacity, hits):
    a small copy to keep or send between processes instead of the padded map."""
    if "gaussians" in map_td.keys():
        map_td = map_td.get("gaussians")
    mean = map_td.get("mean")
    if mean.ndim != 2:
        raise ValueError(f"valid_gaussians: map 'mean' must be (N, 3) (one unbatched map), got {tuple(mean.shape)}")
    n = mean.shape[0]
    valid = map_td.get("valid").reshape(n) if "valid" in map_td.keys() else torch.ones(n, dtype=torch.bool)
    keep = {k: map_td.get(k)[valid].detach().cpu().clone()
            for k in ("mean", "cov", "sem", "opacity", "hits") if k in map_td.keys()}
    return TensorDict(keep, batch_size=[int(valid.sum())])


def _principal_axes(cov: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``cov = R diag(var) R^T`` with R a proper rotation (det +1); every covariance must be SPD."""
    asym = np.abs(cov - cov.transpose(0, 2, 1)).max(axis=(1, 2)) if len(cov) else np.zeros(0)
    scale = np.abs(cov).max(axis=(1, 2)) if len(cov) else np.zeros(0)
    bad = asym > 1e-4 * np.maximum(scale, 1e-300)
    if bad.any():
        raise ValueError(f"export_ply: covariance is not symmetric at Gaussian slot(s) {index[bad][:5].tolist()}")
    var, rot = np.linalg.eigh(0.5 * (cov + cov.transpose(0, 2, 1)))
    bad = ~(var[:, 0] > 0)
    if bad.any():
        raise ValueError(
            "export_ply: covariance is not positive definite at Gaussian slot(s) "
            f"{index[bad][:5].tolist()} (smallest eigenvalue(s) {var[bad, 0][:5].tolist()})"
        )
    rot[np.linalg.det(rot) < 0, :, 2] *= -1.0  # flip one axis: same covariance, a rotation rather than a reflection
    return var, rot


def export_ply(map_td: TensorDictBase, path: str | Path, sh_degree: int = 0) -> Path:
    """Write the valid Gaussians of ``map_td`` as a 3DGS PLY (binary little-endian) at ``path``.

    ``sh_degree`` > 0 (at most 3) adds the ``3 * ((d + 1)^2 - 1)`` higher-order coefficients ``f_rest_*``, all
    zero, for loaders that insist on a fixed degree (the reference ``GaussianModel.load_ply`` asserts degree 3).

    ``map_td`` is one unbatched map (``gaussians/*`` of one env, or a tensordict that holds it under
    ``gaussians``). An empty map gives a valid file with zero vertices. A non-finite value, a non-symmetric or
    non-positive-definite covariance raises ``ValueError`` naming the Gaussian slots. The file is written to a
    temporary name and renamed, so a failure never leaves a partial PLY behind.
    """
    from plyfile import PlyData, PlyElement
    from scipy.spatial.transform import Rotation

    if sh_degree not in (0, 1, 2, 3):
        raise ValueError(f"export_ply: sh_degree must be 0..3, got {sh_degree!r}")
    g = _map_arrays(map_td)
    n = len(g["mean"])
    var, rot = _principal_axes(g["cov"], g["index"])
    quat = np.roll(Rotation.from_matrix(rot).as_quat(), 1, axis=-1) if n else np.zeros((0, 4))  # xyzw -> wxyz
    cls = g["sem"].argmax(-1) if n else np.zeros(0, np.int64)
    p = np.clip(g["opacity"], OPACITY_EPS, 1.0 - OPACITY_EPS)
    n_rest = 3 * ((sh_degree + 1) ** 2 - 1)
    fields = [(name, "f4") for name in _STANDARD] + [(f"f_rest_{i}", "f4") for i in range(n_rest)]
    fields += [(name, "f4") for name in _SEM_FIELDS]
    fields += [("class_id", "u1"), ("hits", "i4")]
    v = np.zeros(n, dtype=fields)
    v["x"], v["y"], v["z"] = g["mean"].T
    for c in range(3):
        v[f"f_dc_{c}"] = (CLASS_RGB[cls, c] - 0.5) / SH_C0
        v[f"scale_{c}"] = 0.5 * np.log(var[:, c])
    for c in range(4):
        v[f"rot_{c}"] = quat[:, c]
    v["opacity"] = np.log(p / (1.0 - p))
    for c, name in enumerate(_SEM_FIELDS):
        v[name] = g["sem"][:, c]
    v["class_id"] = cls
    v["hits"] = np.clip(g["hits"], 0, np.iinfo(np.int32).max)
    comments = [f"pushavoid_trl semantic Gaussian map (3DGS layout, SH degree {sh_degree}, colour = class)",
                "classes: " + " ".join(f"{i}={name}" for i, name in enumerate(NAMES))]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.part")
    try:
        PlyData([PlyElement.describe(v, "vertex")], text=False, byte_order="<", comments=comments).write(str(tmp))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_ply(path: str | Path) -> TensorDict:
    """A PLY written by :func:`export_ply` (or any 3DGS PLY) back into a map TensorDict.

    ``cov`` is rebuilt as ``R diag(exp(scale))^2 R^T`` and ``opacity`` as the sigmoid of the stored logit;
    a file without the ``sem_*`` properties (a plain 3DGS scene) gets an all-background ``sem``.
    """
    from plyfile import PlyData
    from scipy.spatial.transform import Rotation

    data = PlyData.read(str(path))
    if "vertex" not in data:
        raise ValueError(f"{path}: no 'vertex' element, not a Gaussian splat PLY")
    v = data["vertex"].data
    missing = [f for f in _STANDARD if f not in v.dtype.names and not f.startswith("n")]
    if missing:
        raise ValueError(f"{path}: not a 3DGS PLY, lacks {missing}")
    n = len(v)
    mean = np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float64).reshape(n, 3)
    s = np.exp(np.stack([v[f"scale_{c}"] for c in range(3)], -1).astype(np.float64)).reshape(n, 3)
    q = np.stack([v[f"rot_{c}"] for c in range(4)], -1).astype(np.float64).reshape(n, 4)
    if n:
        R = Rotation.from_quat(np.roll(q, -1, axis=-1)).as_matrix()  # wxyz -> xyzw; normalises q, as viewers do
        cov = R @ (s[:, :, None] ** 2 * R.transpose(0, 2, 1))
    else:
        cov = np.zeros((0, 3, 3))
    if all(f in v.dtype.names for f in _SEM_FIELDS):
        sem = np.stack([v[f] for f in _SEM_FIELDS], -1).astype(np.float64).reshape(n, NUM_CLASSES)
    else:
        sem = np.zeros((n, NUM_CLASSES))
        sem[:, 0] = 1.0
    opacity = 1.0 / (1.0 + np.exp(-np.asarray(v["opacity"], np.float64)))
    hits = np.asarray(v["hits"], np.int64) if "hits" in v.dtype.names else np.zeros(n, np.int64)
    f32 = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return TensorDict(mean=f32(mean), cov=f32(cov), sem=f32(sem), opacity=f32(opacity),
                      hits=torch.as_tensor(hits), valid=torch.ones(n, dtype=torch.bool), batch_size=[n])
