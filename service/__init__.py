"""The reach service: HTTP API, trials, telemetry, settings and the ``g1reach`` CLI."""
