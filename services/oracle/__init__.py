"""The oracle / updater service: per device the disagreement oracle on each tick's learner
outputs, the LDA updates when the pool is full, and the announcement of each new model."""
