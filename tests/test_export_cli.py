"""``relight export {usd,blender} RUN_DIR``: the command copies one format's files of a run's
``scene_export`` artifact (real store, real CLI); bad input is a clear message and status 2."""

from __future__ import annotations

import json
from pathlib import Path

from relight.pipeline.store import ArtifactStore
from relight.pipeline.workflow import RUN_META
from relight.service.cli import EXIT_BAD_INPUT, main


def _run_dir(tmp_path: Path) -> Path:
    store = ArtifactStore(tmp_path / "store")
    formats = {"usd": ["scene.usda", "light.ies"], "blender": ["blender_scene.py"]}
    digest = store.put_files(
        {
            "formats.json": json.dumps(formats).encode(),
            "scene.usda": b"#usda 1.0\n",
            "light.ies": b"IES:LM-63-2019\n",
            "blender_scene.py": b"print('room')\n",
        }
    )
    run = tmp_path / "run"
    (run / RUN_META).parent.mkdir(parents=True)
    meta = {
        "store": str(store.root),
        "sources": {},
        "manifest": {},
        "artifacts": {"scene_export": digest},
    }
    (run / RUN_META).write_text(json.dumps(meta))
    return run


def test_export_copies_the_formats_files(tmp_path: Path, capsys):
    run = _run_dir(tmp_path)
    assert main(["export", "usd", str(run), "--executor", "inline"]) == 0
    assert sorted(p.name for p in (run / "export").iterdir()) == ["light.ies", "scene.usda"]
    assert (run / "export" / "light.ies").read_bytes() == b"IES:LM-63-2019\n"
    out = tmp_path / "bl"
    assert main(["export", "blender", str(run), "--out", str(out), "--executor", "inline"]) == 0
    assert [p.name for p in out.iterdir()] == ["blender_scene.py"]
    assert "blender export in" in capsys.readouterr().out


def test_export_of_a_folder_that_is_no_run(tmp_path: Path, capsys):
    (tmp_path / "nothing").mkdir()
    assert (
        main(["export", "usd", str(tmp_path / "nothing"), "--executor", "inline"]) == EXIT_BAD_INPUT
    )
    err = capsys.readouterr().err
    assert "not a relight run directory" in err and str(tmp_path) not in err  # no internal path
