"""One router per resource: jobs, stores, system (health and metrics)."""
