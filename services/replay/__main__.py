"""``python -m orthosis_services.replay FILE`` (the same as ``orthosis replay FILE``)."""

from orthosis_services.replay.replay_command import main

if __name__ == "__main__":
    raise SystemExit(main())
