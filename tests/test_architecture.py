"""The layout is the paper's: each stage one module of its section, imports pointing one way.

``docs/architecture.md`` maps every stage to its file; these tests keep that page, the folder
listing and the import graph honest as the code moves.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from relight.pipeline.executor import plugin_stages

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "relight"
DOC = REPO / "docs" / "architecture.md"
SCIENCE = ("capture", "light", "inverse", "transport", "insertion", "core")
NATIVE = ("embreex", "pycolmap", "open3d", "pymeshlab", "OpenImageIO", "cv2", "mitsuba")
GENERATED = ("relight/service/migrations/versions/",)
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80


def _modules() -> dict[str, Path]:
    """Every module of the package by dotted name."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(REPO).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(path: Path) -> set[str]:
    """The absolute module names a file imports (top-level and inside functions)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{alias.name}" for alias in node.names)
    return names


def _section(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _doc_rows() -> dict[str, str]:
    """``stage -> file`` from the table rows ``| `stage` | `relight/x/y.py` | ...``."""
    rows = {}
    for line in DOC.read_text().splitlines():
        m = re.match(r"\|\s*`(\w+)`\s*\|\s*`(relight/[\w/]+\.py)`\s*\|", line)
        if m:
            rows[m.group(1)] = m.group(2)
    return rows


def test_every_stage_is_one_module_of_its_section_named_after_it():
    specs = plugin_stages(("relight.dag",))
    assert len(specs) >= 13
    rows = _doc_rows()
    assert set(rows) == set(specs), "docs/architecture.md lists other stages than relight.dag"
    modules = {}
    for name, spec in specs.items():
        module = spec.body.__module__
        path = module.replace(".", "/") + ".py"
        assert rows[name] == path, f"{name}: the page says {rows[name]}, the code is in {path}"
        assert _section(module) in SCIENCE and module.rsplit(".", 1)[-1] == name
        assert modules.setdefault(module, name) == name, f"{module} declares two stages"


def test_the_folders_are_the_papers_sections():
    folders = {p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders == set(SCIENCE) | {"pipeline", "service"}


def test_imports_point_service_to_pipeline_from_science():
    for module, path in _modules().items():
        section = _section(module)
        for name in _imports(path):
            if not name.startswith("relight."):
                continue
            target = _section(name)
            if section == "pipeline":
                assert target == "pipeline", f"{module} imports {name}: the engine knows no science"
            elif section in SCIENCE:
                assert target != "service", f"{module} imports {name}"
            elif section == "service":
                assert target in ("pipeline", "service"), f"{module} imports {name}"


def test_native_libraries_only_in_the_science():
    for module, path in _modules().items():
        if _section(module) in ("pipeline", "service"):
            native = {n for n in _imports(path) if n.split(".")[0] in NATIVE}
            assert not native, f"{module} imports {sorted(native)}"


def _library_files() -> list[Path]:
    return [
        p
        for p in _modules().values()
        if not any(str(p.relative_to(REPO)).startswith(g) for g in GENERATED)
    ]


@pytest.mark.parametrize("limit", [MAX_FILE_LINES])
def test_no_library_file_is_two_modules(limit):
    long = {
        str(p.relative_to(REPO)): n
        for p in _library_files()
        if (n := len(p.read_text().splitlines())) > limit
    }
    assert not long, f"files past {limit} lines: {long}"


def test_no_function_is_two_functions():
    long = {}
    for path in _library_files():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = node.end_lineno - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long[f"{path.relative_to(REPO)}:{node.name}"] = lines
    assert not long, f"functions past {MAX_FUNCTION_LINES} lines: {long}"
