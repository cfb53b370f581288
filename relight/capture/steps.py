"""From photographs to a scene: HDR merge, camera and geometry reconstruction (issue 6)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from relight.pipeline.stage import StageContext, StageParams, stage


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
    from relight.capture.steps_hdr import run_hdr_merge

    run_hdr_merge(ctx)


class ReconstructCamerasParams(StageParams):
    max_image_size: int = Field(
        1600, ge=200, description="COLMAP feature extraction image size, px"
    )
    matcher: Literal["exhaustive", "sequential"] = Field(
        "exhaustive", description="feature matching"
    )


@stage(
    name="reconstruct_cameras",
    version="1",
    inputs={"hdr": "hdr", "views": "scene.views", "scale": "scale"},
    optional_inputs={"extra_photos": "photos.reconstruction"},
    outputs=("cameras",),
    params=ReconstructCamerasParams,
    libraries=("pycolmap", "opencv-contrib-python-headless", "open3d", "OpenImageIO", "numpy"),
    exports={"cameras/": "cameras/"},
)
def reconstruct_cameras(ctx: StageContext) -> None:
    """Cameras by COLMAP (pycolmap) from the photos; metric scale from markers or a distance."""
    from relight.capture.steps_recon import run_reconstruct_cameras

    run_reconstruct_cameras(ctx)


class ReconstructGeometryParams(StageParams):
    plane_distance_m: float = Field(0.02, gt=0, description="RANSAC plane inlier distance, metres")
    min_plane_points: int = Field(200, ge=10, description="smallest plane kept, points")
    max_planes: int = Field(12, ge=1, description="planes segmented at most")
    max_num_features: int = Field(8192, ge=100, description="SIFT features per image")
    coverage_stride_px: int = Field(4, ge=1, description="pixel stride of the coverage check")
    objects: bool = Field(True, description="mesh non-planar point clusters as objects")
    seed: int = Field(0, description="random seed (RANSAC)")


@stage(
    name="reconstruct_geometry",
    version="1",
    inputs={"cameras": "cameras", "hdr": "hdr", "views": "scene.views"},
    outputs=("geometry.source",),
    params=ReconstructGeometryParams,
    libraries=("pycolmap", "open3d", "scipy", "embreex", "OpenImageIO", "numpy"),
)
def reconstruct_geometry(ctx: StageContext) -> None:
    """Planar polygons (Open3D RANSAC) and meshes from the reconstruction, with named polygons."""
    from relight.capture.steps_recon import run_reconstruct_geometry

    run_reconstruct_geometry(ctx)
