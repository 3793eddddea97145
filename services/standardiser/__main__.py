"""``python -m orthosis_services.standardiser``."""

from orthosis_services.standardiser.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
