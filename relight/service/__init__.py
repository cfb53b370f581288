"""The REST service (issue 7): FastAPI app, job store, runner, webhooks; see service.app."""
