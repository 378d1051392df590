"""The live supervision process: the FastAPI app (its composition, routes, schemas, auth,
origin checks), settings, the 15 Hz loop, hot swap, the live recorder, metrics, the cockpit and
the dashboard proxy. A face over the workflow layer."""
