"""The episode viewer: recorded steering sessions as server-rendered HTML (``GET /viewer`` on the REST app
when ``orchestrator.record_dir`` is set; ``robocritic view PATH`` for any folder; a static export for
reports). ``model`` reads episodes, ``explain`` says why, ``pages``/``images`` render, ``routes`` serve,
``export`` writes files, ``cli`` is the command."""
