"""The ensemble inference service: per device the core's per-sample step on each feature
vector, publishing learner outputs and intents, adopting oracle updates and config changes
between ticks, and serving the current model."""
