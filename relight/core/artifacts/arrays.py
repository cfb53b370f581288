"""Artifacts stored as a folder of ``.npy`` arrays and one JSON header with a format tag.

Several artifacts are laid out this way (the Pixel Data Array, the patches, the measured patch
radiosity): one ``<name>.npy`` per array, loadable memory-mapped so a reader touches only the
pages it needs, and a small JSON document whose ``format`` names the layout and its version.
These helpers write and read that layout once; each artifact's module says which arrays and
header fields it holds, and which error (naming the file) a bad one raises.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

ErrorType = Callable[[str], Exception]
"""An artifact's error class (or any callable making an exception from a message)."""


def save_arrays(directory: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """Write each array as ``directory/<name>.npy``, C-contiguous (the folder is made)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    for name, arr in arrays.items():
        np.save(directory / f"{name}.npy", np.ascontiguousarray(arr))


def write_header(path: Path, header: Mapping[str, Any]) -> None:
    """Write the JSON header (indented one space per level, as every such artifact is)."""
    Path(path).write_text(json.dumps(header, indent=1))


def read_header(path: Path, fmt: str, error: ErrorType, what: str) -> dict[str, Any]:
    """The JSON header at ``path``, whose ``format`` must be ``fmt``.

    Raises
    ------
    error
        ``"<path>: cannot read <what>: ..."`` for a missing or malformed file, ``"<path>:
        format ..., expected ..."`` for another format tag.
    """
    path = Path(path)
    try:
        header = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise error(f"{path}: cannot read {what}: {exc}") from exc
    if header.get("format") != fmt:
        raise error(f"{path}: format {header.get('format')!r}, expected {fmt!r}")
    return header


def load_array(path: Path, error: ErrorType, what: str, mmap: bool = False) -> np.ndarray:
    """The array of an ``.npy`` file, memory-mapped read-only if ``mmap`` (no pickles).

    Raises
    ------
    error
        ``"<path>: cannot read <what>: ..."`` for a missing or unreadable file.
    """
    try:
        return np.load(path, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise error(f"{path}: cannot read {what}: {exc}") from exc
