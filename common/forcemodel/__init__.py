"""Force predictive models: Bi-GRU + MDN (paper, "Learning Force Predictive Models").

- :mod:`.net`: the network and its config (torch).
- :mod:`.windows`: the sliding windows of velocity and force, one definition for training and
  serving.
- :mod:`.sumrule`: combining several models' window log-likelihoods.
- :mod:`.repository`: ``models/<name>/<version>/`` on disk — save, validate, load.

Used by two services (the predictor serves models, the supervisor's learning procedure trains
them) and by the command line, so it lives in ``common/``.
"""
