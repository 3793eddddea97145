"""The soak: the whole system under a changing load for minutes to hours, with the
therapist's API in use and services killed and frozen at random (seeded), measured from the
outside by a monitor on the bus (``python -m tests.soak --help``)."""
