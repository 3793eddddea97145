"""``python -m orthosis_services.launcher`` — the same as ``orthosis up``."""

from orthosis_services.launcher.up_command import main

if __name__ == "__main__":
    raise SystemExit(main())
