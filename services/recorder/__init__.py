"""The recorder service: subscribes to everything of one or more devices and writes an MCAP
file with one channel per topic and a JSON schema per message type, finished on SIGTERM."""
