"""Core library of adaptive intent inferral for a powered hand orthosis.

Pure computation only: no Zenoh, FastAPI, uvicorn or MCAP imports (a test enforces it).
Services in ``orthosis_services`` wire this library to the bus.
"""

__version__ = "0.1.0"
