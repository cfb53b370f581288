"""Typed load and save of the pipeline's artifacts, one module per artifact kind.

A stage body reads its inputs and writes its outputs through these functions, so the layout of
an artifact's files is written down once: ``light`` and ``materials`` (:mod:`.light`),
``form_factors`` (:mod:`.form_factors`), and small JSON documents (:mod:`.json_files`).
Errors are :class:`relight.pipeline.stage.StageFailure` naming the artifact and the file.
"""
