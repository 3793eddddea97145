"""Offline studies: evaluation of methods on recordings, metrics, the paper's synthetic
experiment, the real-data study and the choice of the armband detector's constants."""
