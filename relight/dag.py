"""The DAG: importing this module registers every stage of relight with the engine.

Stage modules hold a stage's declaration (inputs, outputs, parameters, when a scene needs it)
and its body; heavy libraries are imported inside bodies, so declaring the DAG
(``relight plan``, ``relight validate``) stays fast. The pipeline finds this module by name
(``RELIGHT_PLUGINS``, default ``relight.dag``) and never imports the science itself.
"""

from relight.capture import geometry as _geometry  # noqa: F401
from relight.capture import hdr_merge as _hdr_merge  # noqa: F401
from relight.capture import reconstruct_cameras as _reconstruct_cameras  # noqa: F401
from relight.capture import reconstruct_geometry as _reconstruct_geometry  # noqa: F401
from relight.core import bundle_checks as _bundle_checks  # noqa: F401
from relight.core import export_scene as _export_scene  # noqa: F401
from relight.core import plot_results as _plot_results  # noqa: F401
from relight.insertion import insert_objects as _insert_objects  # noqa: F401
from relight.insertion import pixel_data as _pixel_data  # noqa: F401
from relight.inverse import inverse_radiosity as _inverse_radiosity  # noqa: F401
from relight.inverse import patch_radiosity as _patch_radiosity  # noqa: F401
from relight.light import light_position as _light_position  # noqa: F401
from relight.transport import form_factors as _form_factors  # noqa: F401
from relight.transport import patches as _patches  # noqa: F401
from relight.transport import radiosity as _radiosity  # noqa: F401
from relight.transport import rerender_check as _rerender_check  # noqa: F401

STAGE_PACKAGE = "relight"
"""The stages this plugin declares are those of the modules of this package."""
