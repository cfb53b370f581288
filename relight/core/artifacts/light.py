"""The ``light.position`` artifact that ``light_position`` writes, and the ``light`` and
``materials`` artifacts that ``inverse_radiosity`` writes (Grosch, Müller, Kresse 2003,
sections 2.2-2.4) and the forward stages read.

================================  ===========================================================
``light.position/``               ``light_position.json``: ``position``, ``std_m`` and
``light_position.json``           ``covariance_m2`` of the final answer, ``extent``,
                                  ``source`` (``fit`` or ``fit+photometric``), the blocks
                                  ``fit`` (3D), ``image_fit`` and ``refinement``: reload with
                                  :func:`load_light_position`
``light/light.json``              the spec's ``light.json`` (position, fit, samples, frame) plus
                                  ``extent``, per-sample ``stderr`` and ``patch``, ``summary``,
                                  ``extrapolation`` (prior, symmetry test, per-direction
                                  labels and relative errors)
``light/light.ies``               the goniometric, LM-63-2019 type C, luminance Y in the
                                  luminaire frame; ``[_RELIGHT_COVERAGE]`` labels every
                                  direction, ``[_RELIGHT_PRIOR]`` the extrapolation prior
``light/goniometric.npz``         the RGB table (``gamma_deg``, ``phi_deg``, ``rgb``,
                                  ``nearest_sample_deg``, ``coverage_deg``, ``label``,
                                  ``rgb_stderr``), ``frame``
                                  (``luminaire_from_world``), ``position``, ``extent``: reload
                                  with :func:`load_light`
``materials/materials.json``      ``{polygon: [r, g, b]}`` for every polygon (assumed values for
                                  the unseen) plus ``uncertain: {polygon: reason}``
``materials/materials_errors.json``  per polygon: status, standard error, direct share
================================  ===========================================================
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from relight.core.artifacts.json_files import read_json
from relight.core.goniometric import Goniometric
from relight.core.goniometric_extrapolation import Extrapolation, label_rows, label_solid_angles
from relight.core.light import Light
from relight.core.photometry_ies import write_ies
from relight.pipeline.stage import StageFailure

if TYPE_CHECKING:
    from relight.core.artifacts.patches import Patches
    from relight.inverse.definitions import Reconstruction

LIGHT_POSITION_JSON = "light_position.json"


@dataclass(frozen=True)
class LightPosition:
    """What the ``light.position`` artifact says of the light, as the inversion uses it.

    position_in_world : float64 (3,), world metres (the final answer of ``light_position``)
    extent_m : float64 (3,) metres, the annotated box, or None (a point light)
    fit : the 3D fit's block of ``light_position.json`` (``rms_distance_m``, ...), or None
    uncertainty : :func:`position_uncertainty` of the document
    """

    position_in_world: np.ndarray
    extent_m: np.ndarray | None
    fit: dict | None
    uncertainty: dict | None


def write_light_position(out: Path, document: dict) -> None:
    """``light_position.json`` of the ``light_position`` stage (see the module table)."""
    (Path(out) / LIGHT_POSITION_JSON).write_text(json.dumps(document, indent=1))


def load_light_position(tree: Path) -> LightPosition:
    """The ``light.position`` artifact (a stage's, or the bundle's own ``light.position``)."""
    doc = read_json(Path(tree) / LIGHT_POSITION_JSON, "light.position")
    extent = doc.get("extent")
    return LightPosition(
        np.asarray(doc["position"], dtype=np.float64),
        None if extent is None else np.asarray(extent, float),
        doc.get("fit"),
        position_uncertainty(doc),
    )


def position_uncertainty(light_pos: dict) -> dict | None:
    """The final light position's error as ``light.json`` reports it (None if not given).

    ``std_m`` and ``covariance_m2`` (world axes, metres) of the answer the light_position
    stage settled on, ``source`` (``fit`` or ``fit+photometric``) and, after the photometric
    refinement, how many of the three directions the shadows determined.
    """
    if light_pos.get("std_m") is None:
        return None
    refinement = light_pos.get("refinement") or {}
    out = {
        "std_m": light_pos["std_m"],
        "covariance_m2": light_pos.get("covariance_m2"),
        "source": light_pos.get("source"),
    }
    if "determined_directions" in refinement:
        out["determined_directions"] = refinement["determined_directions"]
    return out


def write_light(
    out: Path, light: Light, rec: Reconstruction, patches: Patches, estimate: LightPosition
) -> None:
    """``light.json``, ``light.ies`` and ``goniometric.npz`` of the light that inverse
    radiosity recovered (``rec``: its intensity samples and figures) at ``estimate``."""
    out = Path(out)
    g = light.goniometric
    names = patches.polygon_names
    samples = [
        {
            "direction": [float(v) for v in d],
            "intensity": [float(v) for v in i],
            "polygon": names[int(patches.polygon[p])],
            "stderr": [float(v) for v in e],
            "patch": int(p),
        }
        for d, i, e, p in zip(
            rec.sample_direction,
            rec.sample_intensity,
            rec.sample_stderr,
            rec.sample_patch,
            strict=True,
        )
    ]
    fit, fit_json = estimate.fit, None
    if fit is not None:
        fit_json = {k: fit[k] for k in ("rms_distance_m", "condition_number", "lines", "planes")}
        fit_json.update({k: v for k, v in fit.items() if k not in fit_json})
    doc = {
        "position": [float(v) for v in light.position_in_world],
        "position_uncertainty": estimate.uncertainty,
        "extent": None if estimate.extent_m is None else [float(v) for v in estimate.extent_m],
        "fit": fit_json,
        "samples": samples,
        "frame": [[float(v) for v in row] for row in light.luminaire_from_world],
        "summary": {
            "units": "photo radiance x m^2 per RGB channel",
            "goniometric_fit_rms_relative": float(g.fit.rms_relative),
            "goniometric_max_relative": float(g.fit.max_relative),
            "covered_solid_angle_sr": float(g.fit.covered_solid_angle_sr),
            "coverage_deg": float(g.coverage_deg),
            "flux": [float(v) for v in g.flux().value],
            "clamped": rec.clamped,
            "joint_roughness": float(rec.roughness),
        },
    }
    ex = getattr(rec, "extrapolation", None)
    if ex is not None:
        doc["extrapolation"] = ex.to_json(g)
    (out / "light.json").write_text(json.dumps(doc, indent=1))
    keywords = {"LUMINAIRE": "reconstructed by inverse radiosity", **coverage_keywords(g, ex)}
    write_ies(g, out / "light.ies", keywords=keywords)
    extra = {} if g.label is None else {"label": g.label}
    if g.rgb_stderr is not None:
        extra["rgb_stderr"] = g.rgb_stderr
    np.savez(
        out / "goniometric.npz",
        gamma_deg=g.gamma_deg,
        phi_deg=g.phi_deg,
        rgb=g.rgb,
        nearest_sample_deg=g.nearest_sample_deg,
        coverage_deg=np.float64(g.coverage_deg),
        frame=light.luminaire_from_world,
        position=light.position_in_world,
        extent=light.extent_m,
        **extra,
    )


def coverage_keywords(g: Goniometric, ex: Extrapolation | None) -> dict[str, str]:
    """IES keywords saying how each direction of the table is known: ``_RELIGHT_PRIOR`` (the
    extrapolation prior and the detected symmetry with its F test), ``_RELIGHT_COVERAGE`` (the
    solid angle of each label, then one line per C plane, one letter per vertical angle: M
    measured, S by symmetry, A assumed, on the table's own grid)."""
    if g.label is None:
        return {}
    shares = label_solid_angles(g)
    head = "sr " + " ".join(f"{k}={v:.4g}" for k, v in shares.items())
    rows = [f"C{p:g} {r}" for p, r in zip(g.phi_deg, label_rows(g), strict=True)]
    out = {"_RELIGHT_COVERAGE": "\n".join([head, "M=measured S=symmetry A=assumed", *rows])}
    if ex is not None:
        prior = ex.prior
        if ex.symmetry is not None:
            t = ex.symmetry.tests[ex.symmetry.symmetry]
            prior += (
                f" symmetry={ex.symmetry.symmetry} chi2/dof={t.chi2_per_dof:.4g} "
                f"F={t.f_statistic:.4g} p={t.p_value:.3g}"
            )
        out["_RELIGHT_PRIOR"] = prior
    return out


def write_materials(out: Path, rec: Reconstruction, polygon_names: list[str]) -> None:
    """``materials.json`` (every polygon + ``uncertain``) and ``materials_errors.json``."""
    out = Path(out)
    doc = {n: [float(v) for v in rec.rho[k]] for k, n in enumerate(polygon_names)}
    doc["uncertain"] = dict(rec.uncertain)
    (out / "materials.json").write_text(json.dumps(doc, indent=1))
    errors = {
        n: {
            "status": rec.status[k],
            "stderr": [float(v) if np.isfinite(v) else None for v in rec.rho_stderr[k]],
            "propagation": [float(v) for v in rec.propagation_rho[k]],
            "direct_share": float(rec.direct_share[k]),
        }
        for k, n in enumerate(polygon_names)
    }
    (out / "materials_errors.json").write_text(json.dumps(errors, indent=1))


def load_light(tree: Path) -> Light:
    """The ``light`` artifact written by ``inverse_radiosity``: a :class:`Light`
    (no sampler yet)."""

    path = Path(tree) / "goniometric.npz"
    try:
        with np.load(path, allow_pickle=False) as d:
            gonio = Goniometric.from_table(
                d["gamma_deg"],
                d["phi_deg"],
                d["rgb"],
                nearest_sample_deg=d["nearest_sample_deg"],
                coverage_deg=float(d["coverage_deg"]),
                label=d["label"] if "label" in d.files else None,
                rgb_stderr=d["rgb_stderr"] if "rgb_stderr" in d.files else None,
            )
            return Light(d["position"], d["extent"], gonio, d["frame"])
    except (OSError, KeyError, ValueError) as exc:
        raise StageFailure(f"light: cannot read {path.name}: {exc}") from None


def load_materials(tree: Path, polygon_names: list[str]) -> np.ndarray:
    """Reflectance (K, 3) per polygon of ``polygon_names`` from a ``materials`` artifact."""
    doc = read_json(Path(tree) / "materials.json", "materials")
    missing = [n for n in polygon_names if n not in doc]
    if missing:
        raise StageFailure(f"materials: no reflectance for polygons {missing}")
    return np.asarray([doc[n] for n in polygon_names], dtype=np.float64)
