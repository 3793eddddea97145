"""The model: its versioned file format, and the rules of which models may follow one another."""
