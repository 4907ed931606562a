"""The user-facing edge: the ``caesar`` CLI (and, later, the FastAPI service)."""
