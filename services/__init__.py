"""The service processes, one package each: ``sim`` (the simulator / robot bridge),
``controller``, ``predictor``, ``supervisor``, ``recorder``, and ``router`` (the embedded Zenoh
router). Each runs as ``python -m services NAME ...`` (:mod:`services.__main__`)."""

SERVICE_MODULES = {
    "sim": "services.sim.service",
    "controller": "services.controller.service",
    "supervisor": "services.supervisor.service",
    "predictor": "services.predictor.service",
    "recorder": "services.recorder.service",
    "router": "services.router.service",
}
"""Each service process's module (its ``add_arguments(parser)`` and ``main(args)``)."""
