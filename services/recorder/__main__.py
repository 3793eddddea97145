"""``python -m orthosis_services.recorder``."""

from orthosis_services.recorder.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
