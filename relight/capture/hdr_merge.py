"""Stage ``hdr_merge``: each view's exposure brackets -> linear radiance (Debevec-Malik).

One camera response is fitted from the view with the most brackets and applied to every
view (one camera took them all). Views whose HDR the bundle already gives are passed
through unchanged. The science is in :mod:`relight.capture.hdr_response` (the response fit),
:mod:`relight.capture.hdr_align` (hand-held brackets) and :mod:`relight.capture.radiance_map`
(the merge).

=================  ==========================================================================
input              ``photos.brackets`` (``brackets.json`` and the LDR files), ``scene.views``,
                   optionally ``photos.given_hdr`` (views the bundle gives as HDR)
output             ``hdr``: ``<view>.exr``, float32 linear, relative units;
                   ``camera_response``: ``response.npy`` (256, 3), ``response.json``,
                   ``response.png``
=================  ==========================================================================
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import Field

from relight.pipeline.stage import StageContext, StageFailure, StageParams, stage

if TYPE_CHECKING:
    from relight.capture.hdr_response import CameraResponse


class HdrMergeParams(StageParams):
    method: Literal["debevec", "robertson"] = Field("debevec", description="camera response fit")
    align: bool = Field(True, description="align hand-held brackets (median threshold bitmaps)")
    samples: int | None = Field(
        None,
        ge=16,
        le=100000,
        description="pixels sampled for the response fit (None: auto; Debevec needs "
        "samples x (brackets - 1) > 255)",
    )
    smoothness: float = Field(50.0, gt=0, description="Debevec-Malik smoothness weight (lambda)")


Stack = tuple[list[np.ndarray], np.ndarray]
"""One view's brackets: uint8 (H, W, 3) RGB images and their exposure times (P,) seconds."""


def _read_stack(tree: Path, entries: list[dict]) -> Stack:
    """The brackets of one view listed in ``brackets.json``, with their exposure times."""
    from relight.capture.hdr_brackets import resolve_exposure_times
    from relight.core.imageio import read_ldr_u8

    paths = [tree / e["file"] for e in entries]
    times = resolve_exposure_times(paths, [e["exposure_time"] for e in entries])
    return [read_ldr_u8(p) for p in paths], times


def _merge_view(
    stack: Stack, response: CameraResponse, p: HdrMergeParams, out_exr: Path
) -> dict[str, Any]:
    """Merge (aligned if ``p.align``) one view's stack into ``out_exr``; its figures."""
    from relight.capture.hdr_align import align_mtb
    from relight.capture.radiance_map import merge_hdr
    from relight.core.imageio import write_exr

    images, times = stack
    shifts = None
    if p.align:
        aligned = align_mtb(images)
        images, shifts = aligned.images, aligned.shifts
    result = merge_hdr(images, times, response, method=p.method)
    write_exr(out_exr, result.radiance)
    return {
        "brackets": len(images),
        "valid_fraction": float(result.valid.mean()),
        "saturated_in_every_frame": int(result.saturated.any(axis=-1).sum()),
        "black_in_every_frame": int(result.black.any(axis=-1).sum()),
        "median_log_std": float(np.median(result.log_std[result.valid])),
        "shifts_px": None if shifts is None else np.asarray(shifts).tolist(),
    }


def _write_response(response: CameraResponse, reference: str, out: Path) -> None:
    """``response.npy``, ``response.json`` and ``response.png`` of the fitted response."""
    from relight.capture.hdr_response import plot_response

    np.save(out / "response.npy", response.curve)
    (out / "response.json").write_text(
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
    plot_response(response, out / "response.png")


@stage(
    name="hdr_merge",
    version="1",
    inputs={"brackets": "photos.brackets", "views": "scene.views"},
    optional_inputs={"given_hdr": "photos.given_hdr"},
    outputs=("hdr", "camera_response"),
    params=HdrMergeParams,
    exports={"camera_response/response.png": "camera_response.png"},
    libraries=("opencv-contrib-python-headless", "OpenImageIO", "numpy"),
)
def hdr_merge(ctx: StageContext) -> None:
    """Merge each view's exposure brackets into linear radiance (Debevec-Malik)."""
    from relight.capture.hdr_align import align_mtb
    from relight.capture.hdr_brackets import HdrMergeError
    from relight.capture.hdr_response import calibrate_response
    from relight.core.artifacts.json_files import read_json
    from relight.core.imageio import ImageReadError

    p = ctx.params
    views = read_json(ctx.input("views") / "views.json", "scene.views")["views"]
    brackets_tree = ctx.input("brackets")
    brackets = read_json(brackets_tree / "brackets.json", "photos.brackets")
    to_merge = [v["name"] for v in views if not v["has_hdr"]]
    if not to_merge:
        raise StageFailure("hdr_merge: every view has an HDR photograph (nothing to merge)")
    out_hdr, out_resp = ctx.output("hdr"), ctx.output("camera_response")
    try:
        # Fit one response on the view with the most brackets
        stacks = {name: _read_stack(brackets_tree, brackets[name]) for name in to_merge}
        reference = max(stacks, key=lambda name: len(stacks[name][0]))
        images, times = stacks[reference]
        if p.align:
            images = align_mtb(images).images
        response = calibrate_response(
            images, times, method=p.method, samples=p.samples, lambda_=p.smoothness
        )
        figures: dict[str, Any] = {
            "reference_view": reference,
            "response_residual_log_rms": response.residual_log_rms,
        }
        # Merge every view with it
        for i, name in enumerate(to_merge):
            figures[name] = _merge_view(stacks[name], response, p, out_hdr / f"{name}.exr")
            ctx.progress((i + 1) / len(to_merge), name)
    except (HdrMergeError, ImageReadError) as exc:
        raise StageFailure(f"hdr_merge: {exc}") from None
    if ctx.has_input("given_hdr"):
        for path in ctx.input("given_hdr").iterdir():
            if path.is_file() and not path.name.startswith("."):
                shutil.copyfile(path, out_hdr / path.name)
    _write_response(response, reference, out_resp)
    ctx.figures.update(figures)
