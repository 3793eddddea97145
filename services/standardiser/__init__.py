"""The feature standardiser service: per device, aligns the sensor topics onto the 100 Hz
sensor-time ticks (``orthosis.features.feature_assembler.FeatureAssembler``), standardises
each tick with the active model's statistics and publishes it as a ``FeatureVector``."""
