"""Trial and campaign reports (analysis) on archives of real in-process service trials."""

import base64
import dataclasses
import json
import re
import shutil
import socket
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)
from fastapi.testclient import TestClient  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

from arm import load_arm_model  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from policy_runtime.energy import build_power_model  # noqa: E402
from service.api import create_app  # noqa: E402
from telemetry.recovery import recover_archive  # noqa: E402
from analysis.campaign_client import run_campaign  # noqa: E402
from analysis.errors import (  # noqa: E402
    ArchiveWithoutPowerWarning,
    CampaignResumeError,
    ReferenceDistributionError,
    TrialArchiveReadError,
)
from analysis.mcap_reader import load_trial_archive  # noqa: E402
from analysis.power_data import load_mcap_trials  # noqa: E402
from analysis.report import campaign_report, trial_report  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.trials import TrialManager  # noqa: E402
from sim_backend.kinematic import KinematicBackend  # noqa: E402
from training.targets import sample_envelope_targets  # noqa: E402

ARM = load_arm_model()
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: Every how many control periods the power-sensing test backend takes a new power sample.
POWER_HOLD_PERIODS = 5
#: Constant offset of the test backend's "measured" power over the model [W] (idle electronics).
POWER_OFFSET_W = 5.0


def _bodies(n, seed):
    targets, _ = sample_envelope_targets(ARM, n, seed)
    return [{"position": targets.p_target_m[i].tolist(),
             "orientation": matrix_to_quat_wxyz(targets.R_target[i]).tolist()} for i in range(n)]


def _run_trials(runs_dir, bodies, backend=None, **settings):
    m = TrialManager(load_settings(runs_dir=runs_dir, realtime=False, telemetry=True, rerun=False, **settings),
                     backend=backend)
    m.start()
    try:
        c = TestClient(create_app(m))
        recs = [c.post("/reach?wait=true", json=b).json() for b in bodies]
        m.telemetry.wait_idle()
        listed = c.get("/trials").json()
    finally:
        m.close()
    return recs, listed


def _read_raw(path):
    """Independent read of an archive with mcap alone: JSON messages by topic."""
    out = {}
    with open(path, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages():
            if ch.message_encoding == "json":
                out.setdefault(ch.topic, []).append(json.loads(msg.data))
    return out


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    """Three real trials through the in-process service (MuJoCo backend): two policy, one min-jerk."""
    runs = tmp_path_factory.mktemp("runs")
    bodies = _bodies(3, seed=7)
    bodies[0]["controller"] = bodies[1]["controller"] = "policy"  # named: the default is min_energy now
    bodies[2]["controller"] = "minjerk"
    recs, listed = _run_trials(runs, bodies)
    assert all(r["status"] in ("succeeded", "failed") for r in recs), recs
    return runs / "archives", recs, listed


def test_load_trial_archive_matches_the_raw_messages(trials):
    archives, recs, _ = trials
    rec = recs[0]
    s = load_trial_archive(archives / f"{rec['id']}.mcap")
    raw = _read_raw(archives / f"{rec['id']}.mcap")
    assert s.trial_id == rec["id"] and s.n_ticks == rec["result"]["ticks"] == len(raw["/joint_state"])
    np.testing.assert_allclose(s.tau_nm, [m["tau_nm"] for m in raw["/joint_state"]])
    np.testing.assert_allclose(s.q_target_rad, [m["q_target_rad"] for m in raw["/command"]])
    assert s.energy_j[-1] == pytest.approx(rec["result"]["energy_j"])
    assert s.energy_total_j == pytest.approx(rec["result"]["energy_j"])
    assert s.measured_power_w is None  # MuJoCo backend: no power sensing
    exc = s.excursion
    assert exc.shape == (s.n_ticks, 7) and np.all(np.abs(exc) <= 1.0 + 1e-9)
    assert s.ik_position_residual_m == pytest.approx(rec["admission"]["ik_position_residual_m"], abs=1e-9)


def test_trial_report_writes_pngs_and_summary(trials, tmp_path):
    from cli.main import main

    archives, recs, _ = trials
    path = archives / f"{recs[1]['id']}.mcap"
    r = trial_report(path, tmp_path / "one")
    for png in (r.trajectory_png, r.energy_png):
        assert png.read_bytes()[:8] == PNG_MAGIC and png.stat().st_size > 10_000
    summary = json.loads(r.summary_json.read_text())
    assert summary["energy_j"] == pytest.approx(recs[1]["result"]["energy_j"])
    assert summary["ticks"] == recs[1]["result"]["ticks"]
    assert sum(summary["energy_terms_share_pct"].values()) == pytest.approx(100.0)
    assert main(["report", str(path), "--out", str(tmp_path / "cli")]) == 0
    assert (tmp_path / "cli" / f"{recs[1]['id']}_trajectory.png").is_file()


def _expected(recs, archives):
    """Campaign numbers recomputed here from the records and the raw archive messages."""
    energies = [r["result"]["energy_j"] for r in recs]
    pos_cm = [100.0 * r["result"]["final_position_error_m"] for r in recs]
    max_tau = [max(abs(v) for m in _read_raw(archives / f"{r['id']}.mcap")["/joint_state"] for v in m["tau_nm"])
               for r in recs]
    steps = [len(_read_raw(archives / f"{r['id']}.mcap")["/joint_state"]) for r in recs]
    return energies, pos_cm, max_tau, steps


def _check_numbers(data, recs, archives):
    energies, pos_cm, max_tau, steps = _expected(recs, archives)
    t = data["table"]
    assert data["n_trials"] == len(recs)
    assert t["energy_j"]["mean"] == pytest.approx(np.mean(energies))
    assert t["position_error_cm"]["median"] == pytest.approx(np.median(pos_cm))
    assert t["tau_abs_max_nm"]["max"] == pytest.approx(max(max_tau))
    assert t["tau_abs_max_nm"]["mean"] == pytest.approx(np.mean(max_tau))
    assert t["steps"]["mean"] == pytest.approx(np.mean(steps))
    assert data["per_joint"]["tau_abs_max_nm"] == pytest.approx(
        np.max([r["result"]["peak_torque_nm"] for r in recs], axis=0).tolist())
    shares = data["energy_term_shares_pct"]
    assert sum(s["mean"] for s in shares.values()) == pytest.approx(100.0)
    assert sum(data["per_joint"]["energy_share_pct_mean"]) == pytest.approx(100.0)
    for tr in data["trials"]:
        assert sum(tr["energy_terms_share_pct"].values()) == pytest.approx(100.0)
    assert data["energy_percentiles_j"]["p50"] == pytest.approx(np.percentile(energies, 50))


def _check_self_contained(html_path):
    text = html_path.read_text()
    srcs = re.findall(r"""src\s*=\s*['"]([^'"]*)""", text)
    assert len(srcs) == 2 and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert base64.b64decode(srcs[0].split(",", 1)[1])[:8] == PNG_MAGIC
    assert not re.search(r"""(href|src)\s*=\s*['"]?(https?:|//)""", text)
    assert "<script" not in text and "<link" not in text


def test_campaign_report_from_archive_directory(trials, tmp_path):
    archives, recs, _ = trials
    ref = tmp_path / "ref.json"
    ref.write_text(json.dumps({"controller": "sim", "episode_energy_j": list(np.linspace(5.0, 200.0, 50))}))
    c = campaign_report(archives, tmp_path / "dir", reference=ref)
    _check_numbers(c.data, recs, archives)
    # IK residual: the admission's, recomputed from the archived IK solution
    assert c.data["table"]["ik_residual_cm"]["mean"] == pytest.approx(
        np.mean([100 * r["admission"]["ik_position_residual_m"] for r in recs]))
    assert c.data["reference"]["percentiles_j"]["p50"] == pytest.approx(np.percentile(np.linspace(5, 200, 50), 50))
    assert json.loads(c.campaign_json.read_text())["table"] == c.data["table"]
    for png in c.figures.values():
        assert png.read_bytes()[:8] == PNG_MAGIC
    _check_self_contained(c.report_html)


def test_campaign_report_from_trials_json(trials, tmp_path):
    from cli.main import main

    archives, recs, listed = trials
    src = tmp_path / "trials.json"
    src.write_text(json.dumps(listed))
    out = tmp_path / "json"
    assert main(["report", "--campaign", str(src), "--archives", str(archives), "--out", str(out)]) == 0
    data = json.loads((out / "campaign.json").read_text())
    _check_numbers(data, recs, archives)
    _check_self_contained(out / "report.html")
    # records alone (no archive here): the record's numbers, time-series metrics missing
    bare = [{**r, "archive_path": None} for r in listed]
    c = campaign_report(bare, tmp_path / "bare")
    assert c.data["table"]["energy_j"]["mean"] == pytest.approx(np.mean([r["result"]["energy_j"] for r in recs]))
    assert c.data["table"]["tau_abs_max_nm"]["max"] == pytest.approx(
        max(max(r["result"]["peak_torque_nm"]) for r in recs))
    assert c.data["table"]["tau_abs_mean_nm"]["n"] == 0
    with pytest.raises(ReferenceDistributionError):
        campaign_report(bare, tmp_path / "bad", reference={"energy_j": {"mean": 1.0, "std": 0.1}})


def test_truncated_archive_is_refused_and_recovered(trials, tmp_path):
    archives, recs, _ = trials
    data = (archives / f"{recs[0]['id']}.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 6 // 10])
    with pytest.raises(TrialArchiveReadError):
        load_trial_archive(cut)
    s = load_trial_archive(recover_archive(cut).output)
    assert s.result is None and 0 < s.n_ticks < recs[0]["result"]["ticks"]
    assert 0 < s.energy_total_j < recs[0]["result"]["energy_j"]


class PowerSensingBackend:
    """Kinematic backend that "measures" power: the model's power + an offset, sampled every
    POWER_HOLD_PERIODS control periods and held in between (as the G1's 1 Hz power report)."""

    name = "kinematic+power"

    def __init__(self) -> None:
        self.inner = KinematicBackend(ARM)
        self.power = build_power_model(ARM)
        self.periods = 0
        self.value_w = self._sample()

    def _sample(self) -> float:
        s = self.inner.read_state()
        return float(self.power.power_w(s.tau_nm[None], s.dq_rad_s[None])[0]) + POWER_OFFSET_W

    def read_state(self):
        return dataclasses.replace(self.inner.read_state(), power_w=self.value_w)

    def write_command(self, command) -> None:
        self.inner.write_command(command)
        self.periods += 1
        if self.periods % POWER_HOLD_PERIODS == 0:
            self.value_w = self._sample()

    def reset(self, q_rad) -> None:
        self.inner.reset(q_rad)

    def close(self) -> None:
        self.inner.close()


def test_load_mcap_trials_for_identification(trials, tmp_path, capsys):
    from cli.power import POWER_TRIAL_LOADERS

    recs, _ = _run_trials(tmp_path / "runs", _bodies(2, seed=11), backend=PowerSensingBackend())
    archives = tmp_path / "runs" / "archives"
    no_power = trials[1][0]["id"]
    shutil.copy(trials[0] / f"{no_power}.mcap", archives / f"{no_power}.mcap")
    with pytest.warns(ArchiveWithoutPowerWarning, match=no_power):
        loaded = load_mcap_trials(archives)
    assert sorted(t.trial_id for t in loaded) == sorted(r["id"] for r in recs)
    for tr in loaded:
        tr.validate()
        s = load_trial_archive(archives / f"{tr.trial_id}.mcap")
        np.testing.assert_allclose(tr.tau_nm, s.tau_nm)
        np.testing.assert_allclose(tr.dq_rad_s, s.dq_rad_s)
        # the value held at tick 0 (sampled before the trial) counts as a sample, then one per new sample
        assert tr.n_joints == 7 and 1 < tr.t_power_s.size <= s.n_ticks // POWER_HOLD_PERIODS + 2
        assert np.all(np.diff(tr.t_power_s[1:]) >= POWER_HOLD_PERIODS * s.dt_s - 1e-9)  # held values deduplicated
        assert np.all(tr.power_w > 0)
    assert POWER_TRIAL_LOADERS["mcap"] == "analysis.power_data:load_mcap_trials"
    # wired into `g1reach power identify`: two short trials are far too little data for 27 parameters
    from cli.main import main

    with pytest.warns(ArchiveWithoutPowerWarning):
        rc = main(["power", "identify", str(archives), "--format", "mcap", "--out", str(tmp_path / "p.toml")])
    assert rc == 2 and "training windows" in capsys.readouterr().err


# --------------------------------------------------------------------- campaign over HTTP
@pytest.fixture()
def http_service(tmp_path):
    """The app under uvicorn in a background thread on a free port (kinematic backend, lock-step)."""
    import uvicorn

    m = TrialManager(load_settings(runs_dir=tmp_path / "svc", backend="kinematic", realtime=False, telemetry=True,
                                   rerun=False))
    m.start()
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(m), host="127.0.0.1", port=port, log_level="warning",
                                           lifespan="off"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    t_end = time.monotonic() + 15.0
    while not server.started and time.monotonic() < t_end:
        time.sleep(0.02)
    assert server.started, "uvicorn did not start"
    yield f"http://127.0.0.1:{port}", m
    server.should_exit = True
    thread.join(10.0)
    m.close()


@pytest.mark.timeout(180)
def test_run_campaign_against_a_live_server(http_service, tmp_path):
    from cli.main import main

    url, m = http_service
    out = tmp_path / "campaign"
    c = run_campaign(url, batches=2, targets=2, seed=3, out_dir=out, progress=False)
    lines = [json.loads(x) for x in (out / "campaign_trials.jsonl").read_text().splitlines()]
    done = [ln for ln in lines if ln["status"] != "rejected"]
    assert sorted((ln["batch"], ln["index"]) for ln in done) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert all(ln["ik_position_residual_m"] < 0.02 and ln["target"]["position_m"][0] >= 0.1 for ln in done)
    for ln in done:
        s = load_trial_archive(out / ln["archive"])
        assert s.n_ticks == ln["record"]["result"]["ticks"]
        assert s.target_p_m == pytest.approx(ln["target"]["position_m"])
    assert c.data["n_trials"] == 4 and c.data["batches"] and len(c.data["batches"]) == 2
    assert c.data["table"]["ik_residual_cm"]["mean"] == pytest.approx(
        np.mean([100 * ln["ik_position_residual_m"] for ln in done]))
    assert {t["ik_residual_source"] for t in c.data["trials"]} == {"campaign_position_ik"}
    assert c.data["table"]["energy_j"]["mean"] == pytest.approx(np.mean([ln["record"]["result"]["energy_j"]
                                                                         for ln in done]))
    _check_self_contained(c.report_html)
    n_trials = len(m.store.list(1000))
    # resume through the CLI: nothing left to run, the report is rewritten
    (out / "report.html").unlink()
    assert main(["campaign", "--url", url, "--batches", "2", "--targets", "2", "--seed", "3", "--out", str(out)]) == 0
    assert len(m.store.list(1000)) == n_trials and (out / "report.html").is_file()
    with pytest.raises(CampaignResumeError):
        run_campaign(url, batches=2, targets=2, seed=4, out_dir=out, progress=False)


def test_campaign_report_on_unknown_source(tmp_path):
    from analysis.errors import CampaignSourceError

    (tmp_path / "empty").mkdir()
    with pytest.raises(CampaignSourceError):
        campaign_report(tmp_path / "empty", tmp_path / "out")
    with pytest.raises(FileNotFoundError):
        campaign_report(tmp_path / "missing.json", tmp_path / "out")
    assert not Path(tmp_path / "out" / "report.html").exists()


def test_campaign_client_terminal_states_are_the_service_s():
    """The campaign client (layer 3) cannot import the service: its terminal states are the API's."""
    from analysis.constants import TERMINAL_STATUSES
    from service.store import TERMINAL

    assert set(TERMINAL_STATUSES) == set(TERMINAL)
