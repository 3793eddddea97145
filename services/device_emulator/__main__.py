"""``python -m orthosis_services.device_emulator``."""

from orthosis_services.device_emulator.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
