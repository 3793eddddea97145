"""The launcher: ``orthosis up`` opens an embedded Zenoh router, trains or loads the model,
starts every service as its own OS process, waits until each is ready, supervises them, and
stops them all cleanly on Ctrl-C / SIGTERM."""
