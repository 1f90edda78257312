"""Session set-up shared by every test module."""


def pytest_sessionstart(session) -> None:
    """Load (or, after a change of a controller module, compile) the controller's numba kernels
    once in this process, before any test starts a controller process: a controller that
    compiled them itself would take most of a minute to come up on a loaded machine."""
    from services.controller.jit import warm_up

    warm_up()
