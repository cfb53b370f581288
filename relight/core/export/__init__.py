"""The recovered room in the tools people use: a USD stage (:mod:`.usd_scene`), a Blender
script (:mod:`.blender_script`) with an IES file re-indexed for Cycles (:mod:`.cycles_ies`),
and plots a person reads (:mod:`.plots`). All read one :class:`.scene.ExportScene`, made from
the run's artifacts by the ``export_scene`` stage (:mod:`relight.core.export_scene`)."""
