"""``g1reach serve``: settings -> trial manager -> telemetry -> FastAPI under uvicorn."""

from __future__ import annotations

import sys

from service.settings import UnsafeSettingsError, load_settings


def banner(settings, manager) -> list[str]:
    """What ``g1reach serve`` prints at start-up: where the API, docs and live rerun are
    (the rerun line only for a server this process runs; a taken port says so)."""
    base = f"http://{settings.host}:{settings.port}"
    lines = [f"g1reach: backend {settings.backend}, policy {manager.actor.name if manager.actor else 'NONE'}, "
             f"runs in {settings.runs_dir}", f"  API      {base}", f"  docs     {base}/docs"]
    if settings.token is None:
        lines.append("  auth     none: any process on this machine may move the arm (set token and operator_token)")
    rerun_url = getattr(manager.telemetry, "rerun_url", None)
    refused = getattr(manager.telemetry, "rerun_refused", None)
    if rerun_url:
        lines.append(f"  rerun    rerun --connect {rerun_url}")
    elif refused:
        lines.append(f"  rerun    OFF: {refused['host']}:{refused['port']} is taken by another process "
                     f"({refused['reason']}); free it or set rerun_grpc_port")
    if manager.interrupted_at_start:
        lines.append(f"  marked {manager.interrupted_at_start} trial(s) interrupted (left running by an earlier process)")
    if manager.latch.active:
        lines.append(f"  FAULT latched: {manager.latch.reason} {manager.latch.details}; the arm is not engaged until "
                     f"an operator resets (POST /reset with the operator token)")
    return lines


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
    manager.start()
    app = create_app(manager, close_manager_on_shutdown=True)
    print("\n".join(banner(settings, manager)))
    try:
        uvicorn.run(app, host=settings.host, port=settings.port, log_level="info")
    finally:
        manager.close()  # already closed by the app's shutdown, unless uvicorn failed to start
        listener.stop()
    return 0
