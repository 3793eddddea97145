"""Services that wire the orthosis core library to the Zenoh bus: one package per process."""
