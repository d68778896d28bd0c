"""Records at the edges (issue 25, item 9): an interrupted trial's archive, strict JSON from
``g1reach eval``, committed results that commands do not overwrite, counters typed
``counter``, ``/docs`` without a network."""

import json
import subprocess
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402

from service.api import create_app  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.store import TrialStore  # noqa: E402
from service.trials import TrialManager  # noqa: E402

#: Messages per test archive [-] and per chunk [bytes] (small chunks: a cut file keeps most).
ARCHIVE_MESSAGES = 200
ARCHIVE_CHUNK_BYTES = 1024


def _write_archive(path, n: int = ARCHIVE_MESSAGES) -> None:
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=ARCHIVE_CHUNK_BYTES)
        w.start(profile="", library="test")
        sid = w.register_schema("tick", "jsonschema", b"{}")
        ch = w.register_channel("/joint_state", "json", sid)
        for k in range(n):
            w.add_message(ch, log_time=k * 10_000_000, data=json.dumps({"tick": k}).encode(), publish_time=k)
        w.finish()


def _read_all(data: bytes) -> int:
    """Messages in an MCAP file, read with mcap's seeking reader (needs a valid summary)."""
    import io

    from mcap.reader import make_reader

    return sum(1 for _ in make_reader(io.BytesIO(data)).iter_messages())


def test_a_trial_that_died_running_gets_its_archive_linked_and_recovered_at_restart(tmp_path):
    """Three trials left running by a SIGKILLed process: one with a whole archive (linked
    as written), one whose archive was cut mid-file (recovered with mcap's stream reader,
    then linked), one without (none)."""
    runs = tmp_path / "runs"
    (runs / "archives").mkdir(parents=True)
    s = TrialStore(runs / "trials.sqlite")
    whole, cut, bare = (s.create("running", {"position_m": [0, 0, 0]}, "policy").id for _ in range(3))
    s.close()
    _write_archive(runs / "archives" / f"{whole}.mcap")
    _write_archive(runs / "archives" / f"{cut}.mcap")
    data = (runs / "archives" / f"{cut}.mcap").read_bytes()
    (runs / "archives" / f"{cut}.mcap").write_bytes(data[: len(data) * 6 // 10])  # the kill, mid-write

    m = TrialManager(load_settings(runs_dir=runs, realtime=False, telemetry=False, rerun=False, backend="kinematic"))
    m.start()
    try:
        c = TestClient(create_app(m))
        rec = c.get(f"/trials/{whole}").json()
        assert rec["status"] == "interrupted" and rec["reason"] == "process_restarted"
        assert rec["archive_path"] == str(runs / "archives" / f"{whole}.mcap")
        assert rec["result"]["archive_recovered"]["intact"] is True
        r = c.get(f"/trials/{whole}/archive")
        assert r.status_code == 200 and _read_all(r.content) == ARCHIVE_MESSAGES

        rec = c.get(f"/trials/{cut}").json()
        assert rec["status"] == "interrupted" and rec["archive_path"] == str(runs / "archives" / f"{cut}.mcap")
        got = rec["result"]["archive_recovered"]
        assert got["intact"] is False and got["stop_reason"] and 0 < got["messages"] < ARCHIVE_MESSAGES
        r = c.get(f"/trials/{cut}/archive")
        assert r.status_code == 200 and _read_all(r.content) == got["messages"]  # a valid file now
        assert not list((runs / "archives").glob("*.recovering*"))

        rec = c.get(f"/trials/{bare}").json()
        assert rec["status"] == "interrupted" and rec["archive_path"] is None
        assert c.get(f"/trials/{bare}/archive").json()["error"] == "no_archive"
    finally:
        m.close()


def test_eval_json_is_strict_json_with_null_for_no_value(tmp_path, monkeypatch):
    """``g1reach eval --json``: a metric without a value (NaN) is written as null."""
    import training.evaluation as ev
    from cli.main import main

    real = ev.evaluate

    def with_a_nan(*args, **kwargs):  # e.g. an energy mean over successes when none succeeded
        out = real(*args, **kwargs)
        return {**out, "energy_success_mean_j": float("nan"), "peak": [np.float64("inf"), 1.0]}

    monkeypatch.setattr(ev, "evaluate", with_a_nan)
    path = tmp_path / "eval.json"
    assert main(["eval", "--controller", "minjerk", "--episodes", "2", "--json", str(path)]) == 0
    text = path.read_text()

    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    doc = json.loads(text, parse_constant=refuse)
    assert doc["energy_success_mean_j"] is None and doc["peak"] == [None, 1.0]


@pytest.fixture()
def repo_with_results(tmp_path, monkeypatch):
    """A git work tree with committed results for the three commands; the cwd."""
    for d in ("reachability", "kp_sweep", "robustness"):
        (tmp_path / "results" / d).mkdir(parents=True)
        (tmp_path / "results" / d / f"{d}.json").write_text('{"committed": true}')
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    subprocess.run(["git", "init", "-q"], cwd=tmp_path, check=True)
    subprocess.run(git + ["add", "results"], cwd=tmp_path, check=True)
    subprocess.run(git + ["commit", "-qm", "results"], cwd=tmp_path, check=True)
    monkeypatch.chdir(tmp_path)
    return tmp_path


class Ran(Exception):
    """The command got past its checks and started its computation."""


@pytest.mark.parametrize("command,module,fn,folder", [
    ("reachability", "training.validation", "reachability", "reachability"),
    ("sweep-gains", "training.validation", "sweep_gains", "kp_sweep"),
    ("robustness", "training.robustness", "run_robustness", "robustness"),
])
def test_results_commands_never_overwrite_committed_results_by_default(repo_with_results, monkeypatch, capsys,
                                                                       command, module, fn, folder):
    import importlib

    from cli.main import main

    calls = []

    def computation(*args, **kwargs):
        calls.append((args, kwargs))
        raise Ran()

    monkeypatch.setattr(importlib.import_module(module), fn, computation)
    committed = repo_with_results / "results" / folder / f"{folder}.json"
    with pytest.raises(SystemExit) as exc:
        main([command])
    message = str(exc.value)
    assert f"results/{folder}" in message and "--out" in message and "--force" in message, message
    assert calls == [] and committed.read_text() == '{"committed": true}'
    with pytest.raises(SystemExit):  # an explicit --out onto committed results: the same
        main([command, "--out", f"results/{folder}"])
    assert calls == []
    with pytest.raises(Ran):  # a new folder runs
        main([command, "--out", str(repo_with_results / "new")])
    with pytest.raises(Ran):  # and --force overwrites on purpose
        main([command, "--force"])
    assert len(calls) == 2


# -------------------------------------------------------------------------- service
@pytest.fixture()
def client(tmp_path):
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False,
                                   backend="kinematic"))
    m.start()
    yield m, TestClient(create_app(m))
    m.close()


def test_total_metrics_are_typed_counter(client):
    m, c = client
    text = c.get("/metrics").text
    totals = sorted({line.split("{")[0].split(" ")[0] for line in text.splitlines()
                     if line and not line.startswith("#") and "_total" in line.split("{")[0].split(" ")[0]})
    assert {"g1reach_trials_started_total", "g1reach_control_ticks_total", "g1reach_record_errors_total"} <= set(totals)
    types = dict(line.split()[2:4] for line in text.splitlines() if line.startswith("# TYPE"))
    for name in totals:
        typed = types.get(name, types.get(name.removesuffix("_total")))  # the TYPE line names either
        assert typed == "counter", (name, typed)
    assert not [line for line in text.splitlines() if "_created" in line]  # no scrape-time "created" series


def test_docs_load_without_a_network(client):
    """/docs references no other host: its script and style come from the service itself."""
    import re

    m, c = client
    page = c.get("/docs")
    assert page.status_code == 200
    urls = re.findall(r'(?:src|href)="([^"]+)"', page.text) + re.findall(r"url: *'([^']+)'", page.text)
    assert urls and all(u.startswith("/") for u in urls), urls
    assert "cdn" not in page.text.lower() and "https://" not in page.text
    for u in urls:
        r = c.get(u)
        assert r.status_code == 200 and len(r.content) > 0, u
    js = [u for u in urls if u.endswith(".js")]
    assert js and any("SwaggerUIBundle" in c.get(u).text for u in js)
