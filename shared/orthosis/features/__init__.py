"""The feature stage: EMG envelopes and multi-rate sensor streams resampled onto the 100 Hz tick
grid, in batch and per sample."""
