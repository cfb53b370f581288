"""One insertion request as the update sees it: its settings, and the scene it casts against.

Grosch, Müller, Kresse 2003, sections 3 and 4 (:mod:`relight.insertion.differential`):
:class:`InsertionSettings` are the parameters of an update (the ``insert_objects`` stage
declares each as a parameter, with these defaults); :class:`InsertionScene` is what every
pass of the update reads: the real scene's BVH, the objects placed in it with their BVHs,
the light with its jittered grid, and the secondary-ray offset.

This module imports no native library (the DAG's declarations read the defaults).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from relight.core.light import Light
    from relight.insertion.inserted_object import InsertedObject
    from relight.transport.raycast import CompositeCaster, ObjectInstance, RayCaster


@dataclass(frozen=True)
class InsertionSettings:
    """Parameters of :func:`relight.insertion.differential.insert_objects`.

    =========================  ============================================================
    ``shadow_rays``            shadow rays per changed pixel (the oracle's most); at
                               supersampled pixels dealt out over the sub-pixels
    ``adaptive``               oracle: start with ``adaptive_min_rays``, 4x more while the
                               standard error of dE exceeds ``oracle_rel_stderr`` x E
    ``supersample``            k: k x k sub-pixels at the objects' pixels (1: none)
    ``change_threshold``       a pixel whose radiance changes less in every channel (relative
                               to the photo) keeps the photo's value exactly
    ``object_rays``            rays per object triangle (form factors, its indirect light)
    ``gather_rays``            final-gather rays per object at pixels near it
    =========================  ============================================================
    """

    shadow_rays: int = 16
    """Shadow rays per recomputed pixel (the oracle's most)."""
    adaptive: bool = False
    """Choose the rays per pixel by the variance oracle."""
    adaptive_min_rays: int = 4
    """The oracle's first pass."""
    oracle_rel_stderr: float = 0.02
    """The oracle adds rays while stderr(dE) > this x the pixel's irradiance."""
    supersample: int = 3
    """k: k x k sub-pixels at pixels that show an object."""
    per_pixel_shafts: bool = True
    """Refine the hierarchy's leaf blocks to single pixels."""
    triangle_test: Literal["auto", "always", "never"] = "auto"
    """Test the objects' triangles against the leaf shafts, not only their bounds:
    ``"always"``, ``"never"``, or ``"auto"`` (for objects filling less than
    ``LOOSE_BOX_FILL`` of their bounding box, where the box culls poorly)."""
    max_candidate_fraction: float = 0.7
    """Stop culling and recompute every pixel when more than this share may change."""
    object_rays: int = 64
    """Rays per object patch for its form factors and indirect light (a square)."""
    patch_points: int = 16
    """Points per real patch for its change of direct light (a square)."""
    gather_rays: int = 16
    """Final-gather rays per object at pixels near it (a square)."""
    gather_min_form_factor: float = 0.05
    """Pixels seeing an object under more than this (bounding sphere) gather its light."""
    gather_max_pixels: int = 200_000
    """At most this many pixels gather (those that see the objects largest)."""
    change_threshold: float = 3e-3
    """Pixels whose radiance changes by less (relative to the photo) keep the photo."""
    radiosity_tol: float = 1e-5
    """Relative error bound of the incremental radiosity solve."""
    max_object_patches: int = 4000
    """Objects with more triangles join the radiosity system as this many patches."""
    ray_offset_m: float | None = None
    """Secondary-ray offset, metres (default: the Pixel Data Array's)."""


@dataclass(frozen=True)
class InsertionScene:
    """The objects of one request placed in the real scene, and the light: what the update's
    shadow rays, form-factor rays and gather rays are cast against.

    Attributes
    ----------
    scene : RayCaster over the real geometry (world frame)
    objects : the inserted objects (at least one)
    instances : their BVHs in their own frames
        (:func:`relight.insertion.inserted_object.build_instances`), in the same order
    light : Light with its sampler (:meth:`relight.core.light.Light.with_sampler`)
    ray_offset_m : float, metres: secondary rays leave surfaces by this much
    """

    scene: RayCaster
    objects: list[InsertedObject]
    instances: list[ObjectInstance]
    light: Light
    ray_offset_m: float

    @cached_property
    def everything(self) -> CompositeCaster:
        """The scene and the objects in one caster (geometry 0 the scene, 1 + m object m)."""
        from relight.transport.raycast import CompositeCaster

        return CompositeCaster(self.scene, self.instances)
