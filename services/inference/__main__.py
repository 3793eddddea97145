"""``python -m orthosis_services.inference``."""

from orthosis_services.inference.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
