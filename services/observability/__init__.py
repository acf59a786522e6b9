"""Observability for the orchestrator: Prometheus metrics (``metrics``) and structured JSON logs that carry
the session id and step seq of the work being done (``logs``). See docs/observability.md."""
