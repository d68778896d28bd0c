"""Fleet reports (issue 28, deliverable 2): ``g1reach report`` and ``g1reach power identify``
on the fleet archive in an S3 bucket (a real S3 protocol server on loopback: moto's server
mode), filtered by robot, date and controller, robots compared; every number held equal to
the local-folder report of the same archives.

The bucket is filled here as the uploader fills it (telemetry.bucket's layout: the MCAP
file under ``robots/<robot>/<yyyy>/<mm>/<dd>/<trial>.mcap`` with its sha256 as object
metadata, an :class:`~telemetry.bucket.IndexEntry` under ``index/<robot>/<trial>.json``),
with real archives written by :class:`telemetry.archive.TrialArchive` from synthetic trials
whose "measured" power is eq:power of the shipped parameters (power.synthetic), so one set
of archives serves the reports and the identification.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import shutil
import socket
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from analysis.errors import ArchiveHashError, EmptySelectionError, FleetFilterError, UnknownRobotError
from analysis.fleet import FleetBucket, FleetSelection, fleet_report
from analysis.fleet_power import identify_by_robot, load_fleet_trials
from analysis.mcap_reader import load_trial_archive
from analysis.power_data import load_mcap_trials
from analysis.report import campaign_report
from policy_runtime.energy import build_power_model
from policy_runtime.tick_record import TickRecord
from power import load_power_params
from power.identify import identify
from power.metrics import energy_metrics
from power.synthetic import synthesize_trials
from telemetry.archive import TrialArchive, TrialMeta
from telemetry.bucket import BucketURL, IndexEntry, archive_key, index_key
from tests.s3_server import FAKE_KEY_ID, FAKE_SECRET, s3_server  # noqa: F401  (the fixture)

#: Control period of the synthetic trials [s] (paper sec:mdp).
DT_S = 0.01
#: Trial length [s] and "measured" power rate [Hz] (eq:power averaged per window, power.synthetic):
#: 8 s at 20 Hz is 160 windows a trial, enough for the 21 parameters of b, c, d with a_i fixed.
TRIAL_S, POWER_RATE_HZ = 8.0, 20.0
#: Power sensor noise [W] (small: the fits must succeed on a robot's 2-3 trials).
NOISE_W = 0.2
#: The identification options of these tests (a_i held at 1.0, no pair terms: 21 parameters).
FIT_ARGS = ["--fix-a", "1.0", "--pairs", "none"]
FIT_KW = {"fix_a": 1.0, "pairs": [], "holdout_fraction": 0.3, "seed": 0}
BUCKET, PREFIX = "g1-fleet", "orchard-a"
#: (robot, trial id, UTC start, controller, status) of the fleet: 3 robots, 3 days, 3 controllers.
FLEET = (
    ("g1-alpha", "a1", "2026-12-01T09:00:00", "min_energy", "succeeded"),
    ("g1-alpha", "a2", "2026-12-02T10:30:00", "policy", "succeeded"),
    ("g1-alpha", "a3", "2026-12-03T23:59:00", "min_energy", "failed"),
    ("g1-bravo", "b1", "2026-12-01T00:00:00", "minjerk", "succeeded"),
    ("g1-bravo", "b2", "2026-12-02T17:45:00", "min_energy", "succeeded"),  # started after b3: the
    ("g1-bravo", "b3", "2026-12-02T08:00:00", "min_energy", "succeeded"),  # folder's order is by name
    ("g1-charlie", "c1", "2026-12-03T06:00:00", "policy", "succeeded"),
    ("g1-charlie", "c2", "2026-12-03T07:00:00", "min_energy", "succeeded"),
)


@dataclass(frozen=True)
class Archive:
    robot: str
    trial_id: str
    start_ns: int
    controller: str
    status: str
    path: Path
    sha256: str
    entry: IndexEntry  # its index object, as the uploader writes it


#: The bucket of these tests.
URL = BucketURL(BUCKET, PREFIX)


def _ns(iso: str) -> int:
    return int(dt.datetime.fromisoformat(iso).replace(tzinfo=dt.timezone.utc).timestamp()) * 1_000_000_000


def _write_archive(path: Path, trial_id: str, controller: str, start_ns: int, status: str, trial, power, arm):
    """A real trial archive of a synthetic trial: joint state, commands, modelled and "measured"
    power (each window's value held from its end, as the G1's power report), result."""
    tau, dq, t = trial.tau_nm, trial.dq_rad_s, trial.t_s
    q = np.clip(arm.q_centre_rad + np.cumsum(dq, axis=0) * DT_S, arm.q_min_rad, arm.q_max_rad)
    terms = power.terms(tau, dq)
    by_term, total = terms.by_term_w(), terms.total_w
    energy = np.cumsum(total) * DT_S
    held = np.searchsorted(trial.t_power_s, t + 1e-9, side="right") - 1
    measured = np.where(held >= 0, trial.power_w[np.maximum(held, 0)], np.nan)
    meta = TrialMeta(trial_id=trial_id, archive_path=path, controller=controller, target_p_m=(0.25, 0.2, 0.1),
                     target_quat_wxyz=(1.0, 0.0, 0.0, 0.0), kp_nm_per_rad=50.0, kd_nm_s_per_rad=1.5, dt_s=DT_S,
                     start_time_ns=start_ns, settings={"backend": "synthetic"})
    a = TrialArchive(meta)
    for k in range(t.size):
        a.write_tick(TickRecord(
            tick=k, t_s=float(t[k]), q_rad=q[k], dq_rad_s=dq[k], tau_nm=tau[k], q_target_rad=q[k],
            dq_cmd_rad_s=dq[k], kp_nm_per_rad=np.full(7, 50.0), kd_nm_s_per_rad=np.full(7, 1.5),
            tau_ff_nm=np.zeros(7), clamped=np.zeros(7, dtype=bool), p_ee_m=np.array([0.25, 0.2, 0.1]),
            quat_ee_wxyz=np.array([1.0, 0, 0, 0]), position_error_m=0.01 * np.exp(-t[k]),
            orientation_error_rad=0.02 * np.exp(-t[k]), power_terms_w={n: float(v[k]) for n, v in by_term.items()},
            power_w=float(total[k]), energy_j=float(energy[k]), lateness_s=1e-4, compute_s=5e-4,
            measured_power_w=float(measured[k])))
    net, duration = float(energy[-1]), t.size * DT_S
    a.close({"status": status, "reason": "success" if status == "succeeded" else "timeout", "ticks": int(t.size),
             "duration_s": duration, "energy_j": net,
             "energy": energy_metrics(net, duration, power.baseline_w).to_dict(),
             "final_position_error_m": 0.002 if status == "succeeded" else 0.06, "final_orientation_error_rad": 0.01,
             "energy_terms_j": {n: float(v.sum() * DT_S) for n, v in by_term.items()},
             "energy_per_joint_j": (terms.per_joint_w.sum(axis=0) * DT_S).tolist()})


@pytest.fixture(scope="module")
def fleet(tmp_path_factory, arm):
    """The fleet's archives on disk, one folder per robot (the local-folder side of every comparison)."""
    root = tmp_path_factory.mktemp("fleet")
    power = build_power_model(arm)
    trials = synthesize_trials(load_power_params(), arm.tau0_nm(), len(FLEET), np.random.default_rng(28),
                               noise_w=NOISE_W, power_rate_hz=POWER_RATE_HZ, duration_s=TRIAL_S, motion="sines")
    out = []
    for (robot, tid, start, ctl, status), trial in zip(FLEET, trials):
        path = root / robot / f"{tid}.mcap"
        path.parent.mkdir(exist_ok=True)
        _write_archive(path, tid, ctl, _ns(start), status, trial, power, arm)
        sha = hashlib.sha256(path.read_bytes()).hexdigest()
        out.append(Archive(robot, tid, _ns(start), ctl, status, path, sha, _index_entry(URL, robot, tid, ctl, status,
                                                                                        path, sha)))
    return out


def _index_entry(url: BucketURL, robot: str, tid: str, ctl: str, status: str, path: Path, sha: str) -> IndexEntry:
    """The index object of an archive, from its MCAP summary and result (as the uploader builds it)."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    stats = summary.statistics
    counts = {summary.channels[cid].topic: n for cid, n in stats.channel_message_counts.items()}
    res = load_trial_archive(path).result
    return IndexEntry(robot, tid, archive_key(url, robot, tid, stats.message_start_time), path.stat().st_size, sha,
                      stats.message_start_time, stats.message_end_time, ctl, status,
                      {k: res["energy"][k] for k in ("net_j", "absolute_j")}, counts)


def _fill(s3, archives, corrupt: str | None = None) -> BucketURL:
    """The bucket as the uploader leaves it; ``corrupt``: that trial's object bytes changed
    after hashing (metadata and index keep the true sha256)."""
    url = URL
    # moto keeps its buckets in-process across server instances: start from an empty store
    urllib.request.urlopen(urllib.request.Request(f"{s3.url}/moto-api/reset", method="POST"), timeout=10).close()
    s3.create_bucket(BUCKET)
    c = s3.client()
    for a in archives:
        e = a.entry
        body = a.path.read_bytes()
        if a.trial_id == corrupt:
            body = body[:1000] + bytes([body[1000] ^ 0xFF]) + body[1001:]
        c.put_object(Bucket=BUCKET, Key=e.key, Body=body, Metadata={"sha256": a.sha256})
        c.put_object(Bucket=BUCKET, Key=index_key(url, a.robot, a.trial_id), Body=e.to_json().encode(),
                     IfNoneMatch="*")
    return url


def _folder(tmp_path: Path, name: str, archives) -> Path:
    d = tmp_path / name
    d.mkdir()
    for a in archives:
        shutil.copy(a.path, d / a.path.name)
    return d


def _ids(report) -> list[str]:
    return sorted(t["trial_id"] for t in report.data["trials"])


# ------------------------------------------------------------------------ selection
#: (filters, the trials they select) over FLEET.
SELECTIONS = (
    (FleetSelection(robots=("g1-bravo",)), ["b1", "b2", "b3"]),
    (FleetSelection(since="2026-12-02", until="2026-12-02"), ["a2", "b2", "b3"]),
    (FleetSelection(since="2026-12-03"), ["a3", "c1", "c2"]),  # a3 at 23:59 UTC on the last day is in
    (FleetSelection(until="2026-12-01T00:00:00Z"), ["b1"]),  # a date-time bound includes its instant
    (FleetSelection(since="2026-12-01T00:00:01"), [t for _r, t, *_ in FLEET if t != "b1"]),  # naive: UTC
    (FleetSelection(controllers=("min_energy",)), ["a1", "a3", "b2", "b3", "c2"]),
    (FleetSelection(robots=("g1-alpha", "g1-charlie"), controllers=("policy",)), ["a2", "c1"]),
    (FleetSelection(robots=("g1-alpha", "g1-bravo"), since="2026-12-02", controllers=("min_energy",)),
     ["a3", "b2", "b3"]),
    (FleetSelection(), [t for _r, t, *_ in FLEET]),
)


def test_filters_select_exactly_the_right_trials(fleet, s3_server):  # noqa: F811
    url = _fill(s3_server, fleet)
    b = FleetBucket(url, endpoint_url=s3_server.url)
    for selection, expected in SELECTIONS:
        chosen, n_indexed = b.select(selection)
        assert sorted(e.trial_id for e in chosen) == sorted(expected), selection
        robots = selection.robots or ("g1-alpha", "g1-bravo", "g1-charlie")
        assert n_indexed == sum(1 for a in fleet if a.robot in robots)  # only the robots asked for are read
        for e in chosen:  # the index entry is the uploader's, the key the layout's
            a = next(a for a in fleet if a.trial_id == e.trial_id)
            assert e.key == archive_key(url, a.robot, a.trial_id, a.start_ns) and e.sha256 == a.sha256


@pytest.mark.parametrize("k", [1, 7])
def test_a_filtered_report_equals_the_folder_report(fleet, s3_server, tmp_path, k):  # noqa: F811
    selection, expected = SELECTIONS[k]
    url = _fill(s3_server, fleet)
    r = fleet_report(url, tmp_path / "bucket", selection, endpoint_url=s3_server.url, cache_dir=tmp_path / "c").report
    assert _ids(r) == sorted(expected)
    # only what the filters select is downloaded
    assert sorted(p.stem for p in (tmp_path / "c").rglob("*.mcap")) == sorted(expected)
    local = campaign_report(_folder(tmp_path, "local", [a for a in fleet if a.trial_id in expected]), tmp_path / "f")
    assert r.data["n_trials"] == local.data["n_trials"] == len(expected)
    assert r.data["table"] == local.data["table"] and r.data["energy_percentiles_j"] == local.data["energy_percentiles_j"]
    assert r.data["per_joint"] == local.data["per_joint"] and r.data["status_counts"] == local.data["status_counts"]
    fleet_only = ("archive", "robot_id", "energy_absolute_j")
    assert [{k: v for k, v in t.items() if k not in fleet_only} for t in r.data["trials"]] == \
        [{k: v for k, v in t.items() if k != "archive"} for t in local.data["trials"]]  # same trials, same order
    assert r.data["fleet"]["selection"] == selection.to_dict()
    assert sorted(t["archive"] for t in r.data["trials"]) == sorted(
        f"s3://{BUCKET}/{archive_key(url, a.robot, a.trial_id, a.start_ns)}" for a in fleet if a.trial_id in expected)
    assert {a["key"] for a in r.data["fleet"]["archives"]} == {archive_key(url, a.robot, a.trial_id, a.start_ns)
                                                                for a in fleet if a.trial_id in expected}


def test_robot_comparison_equals_the_per_robot_folder_reports(fleet, s3_server, tmp_path):  # noqa: F811
    url = _fill(s3_server, fleet)
    r = fleet_report(url, tmp_path / "bucket", endpoint_url=s3_server.url)
    data = json.loads((tmp_path / "bucket" / "campaign.json").read_text())
    assert data["robots"] == r.report.data["robots"] and data["robots"]["n_robots"] == 3
    means = {}
    for robot in ("g1-alpha", "g1-bravo", "g1-charlie"):
        mine = [a for a in fleet if a.robot == robot]
        local = campaign_report(_folder(tmp_path, robot, mine), tmp_path / f"{robot}-report")
        row = data["robots"]["robots"][robot]
        net = [t["energy_j"] for t in local.data["trials"]]
        absolute = [load_trial_archive(a.path).result["energy"]["absolute_j"] for a in mine]
        assert row["n_reaches"] == local.data["n_trials"] == len(mine)
        assert row["status_counts"] == local.data["status_counts"]
        assert row["energy_net_j"]["mean"] == pytest.approx(local.data["table"]["energy_j"]["mean"], rel=1e-12)
        assert row["energy_net_j"]["median"] == pytest.approx(local.data["table"]["energy_j"]["median"], rel=1e-12)
        assert row["energy_net_j"]["p95"] == pytest.approx(np.percentile(net, 95), rel=1e-12)
        assert row["energy_absolute_j"]["mean"] == pytest.approx(np.mean(absolute), rel=1e-12)
        assert row["energy_absolute_j"]["p95"] == pytest.approx(np.percentile(absolute, 95), rel=1e-12)
        assert row["energy_absolute_j"]["mean"] > row["energy_net_j"]["mean"]  # + the idle baseline x duration
        means[robot] = row["energy_net_j"]["mean"]
    spread = data["robots"]["spread_of_robot_means"]["energy_net_j"]
    assert spread["std"] == pytest.approx(np.std(list(means.values())), rel=1e-12)
    assert spread["min"] == min(means.values()) and spread["max"] == max(means.values())
    assert data["robots"]["all"]["n_reaches"] == len(FLEET)
    assert (tmp_path / "bucket" / "energy_per_robot.png").read_bytes()[:4] == b"\x89PNG"
    html = (tmp_path / "bucket" / "report.html").read_text()
    assert "Robots compared" in html and all(robot in html for robot in means)
    # the folder report knows nothing of robots
    assert "robots" not in local.data and "fleet" not in local.data and "robot_id" not in local.data["trials"][0]


# --------------------------------------------------------------------- identification
def test_power_identify_from_the_bucket_equals_the_folder(fleet, s3_server, tmp_path, arm, capsys):  # noqa: F811
    from cli.main import main

    url = _fill(s3_server, fleet)
    everything = _folder(tmp_path, "all", fleet)
    assert main(["power", "identify", str(everything), "--format", "mcap", *FIT_ARGS,
                 "--out", str(tmp_path / "folder.toml")]) == 0
    assert main(["power", "identify", str(url), *FIT_ARGS, "--endpoint-url", s3_server.url,
                 "--out", str(tmp_path / "bucket.toml")]) == 0
    text = capsys.readouterr().out

    def params(p: Path) -> list[str]:
        return [ln for ln in p.read_text().splitlines() if not ln.startswith(("source", "name"))]

    assert params(tmp_path / "bucket.toml") == params(tmp_path / "folder.toml")
    assert "robot g1-charlie" in text and "b[3]" in text
    doc = json.loads((tmp_path / "bucket.robots.json").read_text())
    assert doc["n_robots_identified"] == 3 and doc["fleet"]["n_selected"] == len(FLEET)
    per = {}
    for robot in ("g1-alpha", "g1-bravo", "g1-charlie"):
        folder = _folder(tmp_path, f"id-{robot}", [a for a in fleet if a.robot == robot])
        r = identify(load_mcap_trials(folder), arm.tau0_nm(), **FIT_KW)
        got = doc["robots"][robot]
        assert got["n_trials"] == r.n_trials and got["r2"] == pytest.approx(r.r2, rel=1e-12)
        assert got["parameters"] == pytest.approx(dict(zip(r.names, r.values.tolist())), rel=1e-12)
        per[robot] = got["parameters"]
    for name in ("b[0]", "c[3]", "d[6]"):
        vals = [per[r][name] for r in per]
        st = doc["spread"][name]
        assert st["n"] == 3 and st["mean"] == pytest.approx(np.mean(vals), rel=1e-12)
        assert st["std"] == pytest.approx(np.std(vals), rel=1e-12) and st["min"] == min(vals) and st["max"] == max(vals)
    # the shipped parameters are what the "sensor" measured: every robot's shoulder-pitch copper loss near them
    paper_b0 = float(load_power_params().b[0])
    assert all(abs(per[r]["b[0]"] - paper_b0) < 0.05 * paper_b0 for r in per)


def test_identification_of_a_filtered_selection(fleet, s3_server, arm):  # noqa: F811
    url = _fill(s3_server, fleet)
    ft = load_fleet_trials(url, FleetSelection(controllers=("min_energy",)), endpoint_url=s3_server.url)
    assert {r: sorted(t.trial_id for t in v) for r, v in ft.by_robot.items()} == {
        "g1-alpha": ["a1", "a3"], "g1-bravo": ["b2", "b3"], "g1-charlie": ["c2"]}
    out = identify_by_robot(ft.by_robot, arm.tau0_nm(), **FIT_KW)
    assert out["n_robots_identified"] == 2 and "TooFewTrials" in out["robots"]["g1-charlie"]["error"]
    assert out["spread"]["b[0]"]["n"] == 2


# ------------------------------------------------------------------------ failures
def test_a_corrupted_object_is_refused_naming_its_key(fleet, s3_server, tmp_path, capsys):  # noqa: F811
    from cli.main import main

    url = _fill(s3_server, fleet, corrupt="b2")
    key = archive_key(url, "g1-bravo", "b2", _ns("2026-12-02T17:45:00"))
    with pytest.raises(ArchiveHashError) as err:
        fleet_report(url, tmp_path / "r", FleetSelection(robots=("g1-bravo",)), endpoint_url=s3_server.url,
                     cache_dir=tmp_path / "cache")
    assert err.value.key == key and err.value.expected_sha256 == next(a.sha256 for a in fleet if a.trial_id == "b2")
    assert not (tmp_path / "cache" / "g1-bravo" / "b2.mcap").exists()
    assert not list((tmp_path / "cache").rglob("*.part-*"))
    assert main(["report", "--campaign", str(url), "--robot", "g1-bravo", "--endpoint-url", s3_server.url,
                 "--out", str(tmp_path / "cli")]) == 2
    e = capsys.readouterr().err
    assert key in e and "corrupted" in e and "Traceback" not in e
    # the other robots are untouched
    r = fleet_report(url, tmp_path / "ok", FleetSelection(robots=("g1-alpha",)), endpoint_url=s3_server.url)
    assert _ids(r.report) == ["a1", "a2", "a3"]


def test_the_cache_is_reused_and_rechecked(fleet, s3_server, tmp_path):  # noqa: F811
    url = _fill(s3_server, fleet)
    b = FleetBucket(url, endpoint_url=s3_server.url)
    chosen, _ = b.select(FleetSelection(robots=("g1-charlie",)))
    first = b.fetch(chosen, tmp_path / "cache")
    mtimes = [f.path.stat().st_mtime_ns for f in first]
    again = b.fetch(chosen, tmp_path / "cache")
    assert [f.path.stat().st_mtime_ns for f in again] == mtimes  # not downloaded again
    first[0].path.write_bytes(b"not the archive")  # a damaged cache file is fetched anew
    assert b.fetch(chosen[:1], tmp_path / "cache")[0].path.read_bytes() == fleet[6].path.read_bytes()


def test_bad_input_is_a_clear_error(fleet, s3_server, tmp_path, capsys, monkeypatch):  # noqa: F811
    from cli.main import main

    url = _fill(s3_server, fleet)
    b = FleetBucket(url, endpoint_url=s3_server.url)
    with pytest.raises(UnknownRobotError) as err:
        b.select(FleetSelection(robots=("g1-alpha", "g1-zulu")))
    assert err.value.robot_ids == ["g1-zulu"] and err.value.known == ["g1-alpha", "g1-bravo", "g1-charlie"]
    with pytest.raises(EmptySelectionError):
        b.select(FleetSelection(since="2027-01-01"))
    with pytest.raises(FleetFilterError):
        FleetSelection(since="yesterday")
    with pytest.raises(FleetFilterError):
        FleetSelection(since="2026-12-03", until="2026-12-01")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = f"http://user:pw-in-url@127.0.0.1:{s.getsockname()[1]}"
    out = str(tmp_path / "out")
    cases = [
        (["report", "--campaign", "s3://NO_such", "--out", out], "s3://<bucket>"),
        (["report", "--campaign", str(url), "--robot", "g1-zulu", "--endpoint-url", s3_server.url, "--out", out],
         "g1-zulu"),
        (["report", "--campaign", str(url), "--since", "2027-01-01", "--endpoint-url", s3_server.url, "--out", out],
         "no archive in"),
        (["report", "--campaign", str(url), "--endpoint-url", dead, "--out", out], "cannot reach"),
        (["report", "--campaign", "s3://missing-bucket", "--endpoint-url", s3_server.url, "--out", out],
         "NoSuchBucket"),
        (["report", "--campaign", str(fleet[0].path.parent), "--robot", "g1-alpha", "--out", out], "only with"),
        (["power", "identify", str(url), "--controller", "none", "--endpoint-url", s3_server.url,
          "--out", str(tmp_path / "p.toml")], "no archive in"),
        (["power", "identify", str(url), "--format", "npz", "--out", str(tmp_path / "p.toml")], "--format"),
    ]
    for argv, needle in cases:
        assert main(argv) == 2, argv
        cap = capsys.readouterr()
        assert needle in cap.err and "Traceback" not in cap.err, (argv, cap.err)
        for secret in (FAKE_SECRET, FAKE_KEY_ID, "pw-in-url"):
            assert secret not in cap.err + cap.out
    assert not (tmp_path / "out" / "report.html").exists()


def test_cli_end_to_end_with_the_environment_endpoint(fleet, s3_server, tmp_path, capsys, monkeypatch):  # noqa: F811
    from cli.main import main

    url = _fill(s3_server, fleet)
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server.url)  # boto3's own setting, no flag
    out = tmp_path / "cli"
    assert main(["report", "--campaign", str(url), "--robot", "g1-alpha", "--robot", "g1-bravo", "--since",
                 "2026-12-02", "--controller", "min_energy", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    data = json.loads((out / "campaign.json").read_text())
    assert _ids_of(data) == ["a3", "b2", "b3"]
    assert "g1-alpha" in text and "g1-bravo" in text and "g1-charlie" not in text and "3 of 6 indexed" in text
    for secret in (FAKE_SECRET, FAKE_KEY_ID):
        assert secret not in text and secret not in (out / "campaign.json").read_text()
        assert secret not in (out / "report.html").read_text()
    assert data["fleet"]["endpoint"] == s3_server.url


def _ids_of(data: dict) -> list[str]:
    return sorted(t["trial_id"] for t in data["trials"])
