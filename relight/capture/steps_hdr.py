"""Body of the ``hdr_merge`` stage: each view's brackets -> linear radiance (Debevec-Malik).

One camera response is fitted from the view with the most brackets and applied to every
view (one camera took them all). Views whose HDR the bundle already gives are passed
through unchanged. Outputs: ``hdr`` (``<view>.exr``, float32 linear, relative units) and
``camera_response`` (``response.npy`` (256, 3), ``response.json``, ``response.png``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

from relight.pipeline.stage import StageContext, StageFailure


def _stack(tree: Path, entries: list[dict], view: str):
    from relight.capture.hdr_brackets import resolve_exposure_times
    from relight.core.imageio import read_ldr_u8

    paths = [tree / e["file"] for e in entries]
    times = resolve_exposure_times(paths, [e["exposure_time"] for e in entries])
    images = [read_ldr_u8(p) for p in paths]
    return images, times


def run_hdr_merge(ctx: StageContext) -> None:
    from relight.capture.hdr_fusion import (
        HdrMergeError,
        align_mtb,
        calibrate_response,
        merge_hdr,
        plot_response,
    )
    from relight.core.imageio import ImageReadError, write_exr

    p = ctx.params
    views = json.loads((ctx.input("views") / "views.json").read_text())["views"]
    brackets_tree = ctx.input("brackets")
    brackets = json.loads((brackets_tree / "brackets.json").read_text())
    given = ctx.input("given_hdr") if ctx.has_input("given_hdr") else None
    to_merge = [v["name"] for v in views if not v["has_hdr"]]
    if not to_merge:
        raise StageFailure("hdr_merge: every view has an HDR photograph (nothing to merge)")
    out_hdr, out_resp = ctx.output("hdr"), ctx.output("camera_response")
    try:
        stacks = {name: _stack(brackets_tree, brackets[name], name) for name in to_merge}
        reference = max(stacks, key=lambda name: len(stacks[name][0]))
        images, times = stacks[reference]
        if p.align:
            images = align_mtb(images).images
        response = calibrate_response(
            images, times, method=p.method, samples=p.samples, lambda_=p.smoothness
        )
        figures = {
            "reference_view": reference,
            "response_residual_log_rms": response.residual_log_rms,
        }
        for i, name in enumerate(to_merge):
            images, times = stacks[name]
            shifts = None
            if p.align:
                aligned = align_mtb(images)
                images, shifts = aligned.images, aligned.shifts
            result = merge_hdr(images, times, response, method=p.method)
            write_exr(out_hdr / f"{name}.exr", result.radiance)
            figures[name] = {
                "brackets": len(images),
                "valid_fraction": float(result.valid.mean()),
                "saturated_in_every_frame": int(result.saturated.any(axis=-1).sum()),
                "black_in_every_frame": int(result.black.any(axis=-1).sum()),
                "median_log_std": float(np.median(result.log_std[result.valid])),
                "shifts_px": None if shifts is None else np.asarray(shifts).tolist(),
            }
            ctx.progress((i + 1) / len(to_merge), name)
    except (HdrMergeError, ImageReadError) as exc:
        raise StageFailure(f"hdr_merge: {exc}") from None
    if given is not None:
        for path in given.iterdir():
            if path.is_file() and not path.name.startswith("."):
                shutil.copyfile(path, out_hdr / path.name)
    np.save(out_resp / "response.npy", response.curve)
    (out_resp / "response.json").write_text(
        json.dumps(
            {
                "method": response.method,
                "samples": response.samples,
                "residual_log_rms": response.residual_log_rms,
                "reference_view": reference,
                "black_level": np.asarray(response.black_level).tolist(),
            },
            indent=1,
        )
    )
    plot_response(response, out_resp / "response.png")
    ctx.figures.update(figures)
