"""``python -m orthosis_services.gateway``."""

from orthosis_services.gateway.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
