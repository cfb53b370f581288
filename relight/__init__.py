"""relight: photographs of a room in, its light and materials out, then virtual objects inserted
under that light (Grosch, Mueller and Kresse 2003).

The package is laid out as the paper is: ``capture`` (HDR, cameras, geometry), ``transport``
(ray casting, patches, form factors, radiosity, rendering), ``light`` (§2.4, the light's
position from shadows), ``inverse`` (§2.2-2.3, goniometric and reflectances), ``insertion``
(§3-4, Pixel Data Array, shafts, differential rendering) and ``core`` (what they share), plus
``pipeline`` (the DAG engine, which knows no science) and ``service`` (CLI, REST API). Imports
point ``service -> pipeline <- science``; :mod:`relight.dag` registers every stage.
"""
