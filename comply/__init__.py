"""The ``comply`` command and the offline workflows around the services: launching episodes
(:mod:`comply.launcher`), evaluating them (:mod:`comply.evaluation`), collecting datasets and
training force models (:mod:`comply.training`), sampling scenarios, replaying the detector,
plotting recordings and the models client. Nothing here runs inside a service process."""
