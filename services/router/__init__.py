"""The embedded Zenoh router as a process of its own (:mod:`.service`)."""
