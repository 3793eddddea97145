"""Readers that turn published recordings into ``Recording`` values on the 100 Hz tick grid."""
