"""``python -m orthosis_services.motor_bridge``."""

from orthosis_services.motor_bridge.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
