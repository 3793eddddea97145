"""``python -m orthosis_services.foxglove_bridge``."""

from orthosis_services.foxglove_bridge.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
