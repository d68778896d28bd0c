"""The service's composition root and the telemetry sink protocol it wires in."""

import pytest

pytest.importorskip("fastapi")

from service.composition import compose  # noqa: E402
from service.recording import NullTelemetry  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402
from telemetry.hub import TelemetryHub  # noqa: E402
from telemetry.process import TelemetryProcess  # noqa: E402
from telemetry.sink import TelemetrySink  # noqa: E402


@pytest.mark.parametrize("cls", [TelemetryHub, TelemetryProcess, NullTelemetry])
def test_every_telemetry_declares_the_sink_protocol(cls):
    assert TelemetrySink in cls.__mro__  # declared, not only shaped alike
    for name in ("begin_trial", "sink", "end_trial", "close", "dropped"):
        assert hasattr(cls, name), (cls, name)


def test_the_manager_runs_what_the_composition_root_built(tmp_path):
    settings = load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False,
                             backend="kinematic")
    parts = compose(settings)
    assert isinstance(parts.telemetry, NullTelemetry) and isinstance(parts.telemetry, TelemetrySink)
    assert parts.loop.sink is None  # the manager attaches its own hand-off
    m = TrialManager(settings, composition=parts)
    m.start(control_thread=False)
    try:
        assert m.backend is parts.backend and m.loop is parts.loop and m.safety is parts.safety
        assert m.store is parts.store and m.telemetry is parts.telemetry and m.actor is parts.actor
        assert m.loop.sink == m._sink
        assert m.limits is parts.limits and m.base_config is parts.base_config
    finally:
        m.close()
