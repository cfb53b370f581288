"""The DAG: every stage's declaration (inputs, outputs, parameters, when a scene needs it).

Bodies are thin: they load their input artifacts, call the science in ``stages/*.py`` and
write their outputs. Heavy libraries are imported inside bodies, so declaring the DAG
(``relight plan``, ``relight validate``) stays fast.
"""

from stages.steps import capture, checks, insertion, light, scene, transport  # noqa: F401
