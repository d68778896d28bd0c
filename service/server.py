"""``g1reach serve``: settings -> trial manager -> telemetry -> FastAPI under uvicorn."""

from __future__ import annotations

import sys

from service.settings import UnsafeSettingsError, load_settings


def serve(config_file=None, **overrides) -> int:
    import uvicorn
    from pydantic import ValidationError

    try:
        settings = load_settings(config_file, **overrides)
    except (ValidationError, UnsafeSettingsError) as exc:
        print(f"g1reach serve: refusing to start: {exc}", file=sys.stderr)
        return 2
    from service.api import create_app
    from service.logs import configure_logging
    from service.trials import TrialManager

    listener = configure_logging()

    manager = TrialManager(settings)
    rerun_url = getattr(manager.telemetry, "rerun_url", None)
    manager.start()
    app = create_app(manager, close_manager_on_shutdown=True)
    base = f"http://{settings.host}:{settings.port}"
    print(f"g1reach: backend {settings.backend}, policy {manager.actor.name if manager.actor else 'NONE'}, "
          f"runs in {settings.runs_dir}")
    print(f"  API      {base}\n  docs     {base}/docs")
    if rerun_url:
        print(f"  rerun    rerun --connect {rerun_url}")
    if manager.interrupted_at_start:
        print(f"  marked {manager.interrupted_at_start} trial(s) interrupted (left running by an earlier process)")
    if manager.latch.active:
        print(f"  FAULT latched: {manager.latch.reason} {manager.latch.details}; the arm is not engaged until an "
              f"operator resets (POST /reset with the operator token)")
    try:
        uvicorn.run(app, host=settings.host, port=settings.port, log_level="info")
    finally:
        manager.close()  # already closed by the app's shutdown, unless uvicorn failed to start
        listener.stop()
    return 0
