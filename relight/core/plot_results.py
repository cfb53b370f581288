"""Stage ``plot_results``: pictures of a run a person reads (issue 15).

``goniometric.png`` (next to ``light.ies``): the recovered goniometric's polar curves in its
C-planes, measured and extrapolated directions marked
(:func:`relight.core.export.plots.goniometric_plot`); ``plots/<view>_error.png``: each
view's re-render error map from ``rerender_check`` (``plots/`` holds both). The camera
response curve is ``hdr_merge``'s own ``camera_response.png``.
"""

from __future__ import annotations

from pydantic import Field

from relight.pipeline.stage import StageContext, StageParams, stage


class PlotParams(StageParams):
    error_map_max: float = Field(
        0.2, gt=0, le=10, description="relative error at the top of the error maps' colour bar"
    )


@stage(
    name="plot_results",
    version="2",  # goniometric polar curves, error maps (plots/ holds both)
    inputs={"light": "light", "rerender": "rerender"},
    outputs=("plots",),
    params=PlotParams,
    libraries=("matplotlib", "numpy"),
    exports={"plots/goniometric.png": "goniometric.png", "plots/": "plots/"},
)
def plot_results(ctx: StageContext) -> None:
    """The goniometric's polar curves and every view's re-render error map as PNGs."""
    from relight.core.artifacts.light import load_light
    from relight.core.export.plots import error_map_plot, goniometric_plot
    from relight.core.imageio import read_image

    out = ctx.output("plots")
    light = load_light(ctx.input("light"))
    curves = goniometric_plot(light.goniometric, out / "goniometric.png")  # type: ignore[arg-type]
    views = sorted(ctx.input("rerender").glob("*_error.exr"))
    for path in views:
        view = path.name[: -len("_error.exr")]
        error_map_plot(
            read_image(path), out / f"{view}_error.png",
            f"{view}: re-render against the photograph", ctx.params.error_map_max,
        )  # fmt: skip
    measured = sum(int(c.measured.sum()) for c in curves)
    total = sum(c.measured.size for c in curves)
    ctx.figures.update(plotted_views=len(views), measured_share_of_plotted=measured / total)
