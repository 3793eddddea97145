"""The `orthosis` command line: one subcommand per job, each a thin wrapper over a library."""
