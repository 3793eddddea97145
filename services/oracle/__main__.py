"""``python -m orthosis_services.oracle``."""

from orthosis_services.oracle.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
