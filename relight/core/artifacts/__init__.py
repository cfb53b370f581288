"""Typed load and save of the pipeline's artifacts, one module per artifact kind.

A stage body reads its inputs and writes its outputs through these functions, so the layout of
an artifact's files is written down once:

==================  =================================================================
module              artifact kind
==================  =================================================================
``arrays``          the shared ``.npy`` / header helpers the array artifacts use
``cameras``         ``cameras`` (a COLMAP model as :class:`relight.core.cameras` reads it)
``form_factors``    ``form_factors`` (``F.npy`` and its row standard errors)
``geometry``        ``geometry`` (the PLY with its polygon attribute) and its source
``hdr``             ``hdr`` (one linear radiance photograph per view)
``json_files``      small JSON documents (``views.json``, ``light_position.json``, ...)
``light``           ``light`` (a :class:`relight.core.light.Light`) and ``materials``
``patches``         ``patches`` (:class:`relight.core.artifacts.patches.Patches`)
``pixel_data``      ``pixel_data`` (the Pixel Data Array and the pixel-shaft hierarchy)
``radiosity``       ``radiosity`` (patch radiosities and direct irradiance)
==================  =================================================================

Errors are :class:`relight.pipeline.stage.StageFailure` naming the artifact and the file.
"""
