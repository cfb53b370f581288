"""The ``radiosity`` artifact that the ``radiosity`` stage writes (Grosch, Müller, Kresse 2003,
section 2.1: B = rho (E + F B) with the recovered light and reflectances) and the re-render
check and the object insertion read.

==================================  ========================================================
``radiosity/B.npy``                 float64 (P, 3) radiosity per patch (pi x radiance)
``radiosity/E_direct.npy``          float64 (P, 3) patch-averaged direct irradiance, and
``radiosity/E_direct_stderr.npy``   its standard error over the patch's points
``radiosity/E_indirect.npy``        float64 (P, 3) ``F @ B``, what each patch receives
``radiosity/reflectance.npy``       float64 (P, 3) albedo per patch
``radiosity/radiosity.json``        solver report: method, residual, error bound, q,
                                    iterations, matvecs, converged, tolerance
==================================  ========================================================
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from relight.pipeline.stage import StageFailure

if TYPE_CHECKING:
    from relight.core.artifacts.patches import Patches
    from relight.transport.forward_solution import ForwardSolution
    from relight.transport.indirect import PatchSolution

FORMAT = "relight-radiosity/1"
"""The ``format`` of ``radiosity.json``."""


def save_radiosity(fs: ForwardSolution, directory: Path) -> None:
    """Write a forward solution as the ``radiosity`` artifact (see the module docstring)."""
    directory = Path(directory)
    sol, rep = fs.solution, fs.report
    np.save(directory / "B.npy", sol.B)
    np.save(directory / "E_direct.npy", fs.E_direct)
    np.save(directory / "E_direct_stderr.npy", fs.E_direct_stderr)
    np.save(directory / "E_indirect.npy", sol.E_indirect)
    np.save(directory / "reflectance.npy", sol.reflectance)
    doc = {
        "format": FORMAT,
        "patches": int(sol.B.shape[0]),
        "method": rep.method,
        "tolerance": rep.tol,
        "converged": bool(rep.converged),
        "residual": rep.residual.tolist(),
        "error_bound": rep.error_bound.tolist(),
        "relative_error_bound": rep.relative_error_bound.tolist(),
        "q": rep.q.tolist(),
        "iterations": rep.iterations.tolist(),
        "matvecs": rep.matvecs.tolist(),
        "seconds": fs.seconds,
    }
    (directory / "radiosity.json").write_text(json.dumps(doc, indent=1))


def load_radiosity(tree: Path, patches: Patches) -> PatchSolution:
    """The :class:`relight.transport.indirect.PatchSolution` of a ``radiosity`` artifact over
    ``patches``."""
    from relight.transport.indirect import IndirectError, PatchSolution

    tree = Path(tree)
    try:
        doc = json.loads((tree / "radiosity.json").read_text())
        arrays = {
            n: np.load(tree / f"{n}.npy", allow_pickle=False)
            for n in ("B", "E_indirect", "reflectance")
        }
    except (OSError, ValueError) as exc:
        raise StageFailure(f"radiosity: cannot read the artifact: {exc}") from None
    if doc.get("format") != FORMAT or doc.get("patches") != len(patches):
        raise StageFailure(
            f"radiosity: format {doc.get('format')!r} with {doc.get('patches')} patches, "
            f"expected {FORMAT!r} with {len(patches)} (made from other patches?)"
        )
    try:
        return PatchSolution(patches, arrays["B"], arrays["E_indirect"], arrays["reflectance"])
    except IndirectError as exc:
        raise StageFailure(f"radiosity: {exc}") from None


def load_direct_irradiance(tree: Path) -> np.ndarray:
    """float64 (P, 3): the patch-averaged direct irradiance ``E_direct`` of the artifact."""
    try:
        return np.load(Path(tree) / "E_direct.npy", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise StageFailure(f"radiosity: cannot read E_direct.npy: {exc}") from None
