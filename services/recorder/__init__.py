"""The recorder: every comply message into Rerun, one recording per episode.

Modules: ``batches`` (what is logged, as numpy records), ``mapping`` (message type → batches),
``scene`` (the 3-D arm, surface and path), ``sink`` (the Rerun recording stream),
``blueprint`` (the default layout, the paper's Fig. 7), ``recording_id`` (ids shared across
processes), ``service`` (the process), ``readback`` (reading an .rrd back), ``plot``
(``comply plot``), ``viewer`` (``comply view``). Only this package imports rerun.
"""
