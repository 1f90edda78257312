"""The predictor service: serves force predictive models and publishes the anomaly score.

- :mod:`.config`: ``PredictorConfig`` (command line / TOML).
- :mod:`.buffer`: the per-tick ring buffer (gaps, repeats, new episodes).
- :mod:`.scorer`: a served model, an immutable ``ModelSet`` and how it scores a window.
- :mod:`.stream`: the scoring schedule and the tick-boundary swap, without Zenoh.
- :mod:`.requests`: wire format of the models queryable.
- :mod:`.hotswap`: load / unload / weights / watch against a running stream.
- :mod:`.service`: the Zenoh process; :mod:`.client`: ``comply models``.
"""
