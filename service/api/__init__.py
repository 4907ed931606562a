"""The REST API as routers (one per resource), their shared dependencies, and the metrics they record."""
