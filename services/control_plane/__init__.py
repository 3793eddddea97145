"""The therapists' control plane: FastAPI service, SQLite store, web page."""
