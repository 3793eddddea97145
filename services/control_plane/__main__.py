"""``python -m orthosis_services.control_plane``."""

from orthosis_services.control_plane.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
