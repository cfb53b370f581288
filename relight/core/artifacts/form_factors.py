"""The ``form_factors`` artifact: ``F.npy`` (P, P) float32 and, if present, ``row_stderr.npy``
(P,), or ``form_factors.npz`` with the same keys; the ``form_factors`` stage also writes
``row_sum.npy`` (P,)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from relight.pipeline.stage import StageFailure


def load_form_factors(tree: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """F (P, P) float32 and its row standard errors (P,) or None, from a form_factors tree."""
    npz = tree / "form_factors.npz"
    try:
        if npz.is_file():
            with np.load(npz, allow_pickle=False) as data:
                return data["F"], (data["row_stderr"] if "row_stderr" in data else None)
        F = np.load(tree / "F.npy", mmap_mode="r", allow_pickle=False)
        err = tree / "row_stderr.npy"
        return F, (np.load(err, allow_pickle=False) if err.is_file() else None)
    except (OSError, ValueError, KeyError) as exc:
        names = sorted(p.name for p in tree.iterdir())
        raise StageFailure(
            f"form_factors: expected F.npy (+ row_stderr.npy) or form_factors.npz with F; "
            f"the artifact holds {names} ({exc})"
        ) from None


def write_form_factors(
    out: Path, F: np.ndarray, row_stderr: np.ndarray, row_sum: np.ndarray
) -> None:
    """``F.npy`` (P, P) float32, ``row_stderr.npy`` and ``row_sum.npy`` (P,) float64."""
    out = Path(out)
    np.save(out / "F.npy", F)
    np.save(out / "row_stderr.npy", row_stderr)
    np.save(out / "row_sum.npy", row_sum)
