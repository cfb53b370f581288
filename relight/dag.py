"""The DAG: importing this module registers every stage of relight with the engine.

Stage modules hold a stage's declaration (inputs, outputs, parameters, when a scene needs it)
and its body; heavy libraries are imported inside bodies, so declaring the DAG
(``relight plan``, ``relight validate``) stays fast. The pipeline finds this module by name
(``RELIGHT_PLUGINS``, default ``relight.dag``) and never imports the science itself.
"""

from relight.capture import steps as _capture  # noqa: F401
from relight.core import bundle_checks as _bundle_checks  # noqa: F401
from relight.insertion import steps as _insertion  # noqa: F401
from relight.light import steps as _light  # noqa: F401
from relight.transport import steps as _transport  # noqa: F401
from relight.transport import steps_scene as _scene  # noqa: F401

STAGE_PACKAGE = "relight"
"""The stages this plugin declares are those of the modules of this package."""
