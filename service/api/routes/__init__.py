"""One router per resource: jobs, stores, runs (training runs), system (health and metrics), ui (the dashboard)."""
