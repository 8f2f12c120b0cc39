"""The FastAPI service: alarms, per-train wheel reports, recordings, health."""
