"""Benchmarks: run as modules (python -m tests.benchmarks.<name>); not collected by pytest."""
