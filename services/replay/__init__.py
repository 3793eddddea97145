"""Replay of a recording into the live pipeline."""
