"""Small JSON documents inside artifacts (``views.json``, ``light_position.json``, ...)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from relight.pipeline.stage import StageFailure


def read_json(path: Path, what: str) -> Any:
    """The JSON document at ``path``; a :class:`StageFailure` naming ``what`` (the artifact)
    and the file if it cannot be read."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise StageFailure(f"{what}: cannot read {Path(path).name}: {exc}") from None
