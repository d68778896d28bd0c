"""Telemetry: MCAP archive per trial, non-blocking sink, SIGKILL recovery, rerun .rrd output."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader

from arm.model import embedded_model_path, file_sha256
from robot_link.health import RobotHealth
from telemetry.archive import ArchiveRecoveryError, TrialMeta, TrialMetaError
from telemetry.archive_schemas import JSON_CHANNELS, PROTOBUF_CHANNELS
from telemetry.errors import TrialSequenceError
from telemetry.hub import TelemetryHub
from telemetry.recovery import recover_archive
from tests.telemetry_helpers import DT_S, N_OBS, synthetic_meta, synthetic_record

REPO = Path(__file__).resolve().parents[1]
N_TICKS = 200
CARD = {"name": "synthetic-policy", "weights_sha256": "ab" * 32, "eval": {"success_rate": 0.9}}
SAFETY_EVENT = {"tick": 150, "reason": "joint_velocity", "message": "joint_velocity: elbow 13 rad/s",
                "joint": "left_elbow_joint", "value": 13.0, "limit": 12.0, "unit": "rad/s"}


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes ``json`` messages (mcap ships no JSON decoder)."""

    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def protobuf_decoder_factory():
    """mcap-protobuf-support's decoder (pinned in requirements.lock); else one built from
    the schema's FileDescriptorSet with google.protobuf, which is what it does."""
    try:
        from mcap_protobuf.decoder import DecoderFactory

        return DecoderFactory()
    except ImportError:
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        class _Pb(McapDecoderFactory):
            def decoder_for(self, message_encoding, schema):
                if message_encoding != "protobuf" or schema is None:
                    return None
                pool = descriptor_pool.DescriptorPool()
                for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
                    pool.Add(fd)
                cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
                return cls.FromString

        return _Pb()


@pytest.fixture(scope="module")
def records(arm):
    out, e = [], 0.0
    for k in range(N_TICKS):
        r = synthetic_record(arm, k, energy_j=e)
        e = r.energy_j
        out.append(r)
    return out


@pytest.fixture(scope="module")
def archive(arm, records, tmp_path_factory):
    """One 200-tick trial written through the hub (as fast as the thread goes)."""
    path = tmp_path_factory.mktemp("arch") / "runs" / "archives" / "t-200.mcap"
    hub = TelemetryHub(arm)
    hub.begin_trial(synthetic_meta("t-200", path, CARD))
    robot = RobotHealth(np.tile([40.0, 55.0], (7, 1)), np.array([0, 0, 0, 0x200, 0, 0, 0]), 5, np.zeros(3),
                        np.array([1.0, 0, 0, 0]))
    for r in records:
        assert hub.sink(r)
        if r.tick % 10 == 0:  # the service's /health rate
            assert hub.health(r.t_s, {"tick": r.tick, "winding_c": np.full(7, 55.0), "casing_c": np.full(7, 40.0),
                                      "source": "measured", "model_winding_c": np.full(7, 54.0), "robot": robot,
                                      "battery": None})
    result = {"status": "aborted", "reason": "joint_velocity", "ticks": N_TICKS, "energy_j": records[-1].energy_j,
              "final_position_error_m": float("nan"), "safety_events": [SAFETY_EVENT],
              "measured_energy": {"energy_j": 2.0, "samples_t_v_a_soc": [[0.0, 50.4, 0.2, 90.0], [0.05, 50.4, 0.3, 90.0]]}}
    hub.end_trial(result)
    stats = hub.close()
    return path, stats, list(hub.errors)


def _read_all(path):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[protobuf_decoder_factory(), JsonDecoderFactory()])
        summary = reader.get_summary()
        msgs = list(reader.iter_decoded_messages())
        attachments = list(reader.iter_attachments())
        metadata = list(reader.iter_metadata())
    return summary, msgs, attachments, metadata


def test_archive_channels_counts_and_decoding(archive, records, arm):
    path, stats, errors = archive
    assert errors == [] and stats.write_errors == 0 and stats.dropped_records == 0
    summary, msgs, _, _ = _read_all(path)
    counts: dict[str, int] = {}
    for _, ch, _, _ in msgs:
        counts[ch.topic] = counts.get(ch.topic, 0) + 1
    per_tick = ["/joint_state", "/command", "/policy/observation", "/policy/action", "/power", "/tracking",
                "/loop_timing", "/ee/pose", "/tf"]
    expected = {**{t: N_TICKS for t in per_tick}, "/ee/target": 1, "/tf_static": 1, "/result": 1,
                "/events": 3,  # trial start, the safety event, trial end
                "/health": N_TICKS // 10, "/battery": 2}
    assert counts == expected
    assert set(counts) == set(JSON_CHANNELS) | set(PROTOBUF_CHANNELS)
    assert stats.written_messages == sum(expected.values()) == summary.statistics.message_count
    # schemas: foxglove protobuf for poses, transforms, logs; jsonschema for the rest
    enc = {ch.topic: (summary.schemas[ch.schema_id].encoding, summary.schemas[ch.schema_id].name)
           for ch in summary.channels.values()}
    assert enc["/ee/pose"] == ("protobuf", "foxglove.PoseInFrame")
    assert enc["/tf"] == ("protobuf", "foxglove.FrameTransforms")
    assert enc["/events"] == ("protobuf", "foxglove.Log")
    assert enc["/joint_state"] == ("jsonschema", "g1reach.JointState")

    by_topic: dict[str, list] = {}
    for _, ch, msg, dec in msgs:
        by_topic.setdefault(ch.topic, []).append((msg, dec))
    k = 123
    rec = records[k]
    msg, js = by_topic["/joint_state"][k]
    assert msg.sequence == k and js["tick"] == k
    np.testing.assert_allclose(js["q_rad"], rec.q_rad)
    np.testing.assert_allclose(js["tau_nm"], rec.tau_nm)
    # required fields of each JSON schema are present
    for topic, (_, schema) in JSON_CHANNELS.items():
        for _, dec in by_topic[topic]:
            assert set(schema.get("required", [])) <= set(dec)
    cmd = by_topic["/command"][k][1]
    assert cmd["clamped"] == [bool(c) for c in rec.clamped] and cmd["kp_nm_per_rad"] == [50.0] * 7
    assert len(by_topic["/policy/observation"][k][1]["observation"]) == N_OBS
    pw = by_topic["/power"][k][1]
    assert pw["measured_w"] is None  # NaN -> null
    assert pw["energy_j"] == pytest.approx(rec.energy_j) and set(pw["terms_w"]) == set(rec.power_terms_w)
    # time stamps: start + t_s
    start_ns = by_topic["/ee/target"][0][0].log_time
    assert msg.log_time - start_ns == round(rec.t_s * 1e9)
    pose = by_topic["/ee/pose"][k][1]
    np.testing.assert_allclose([pose.pose.position.x, pose.pose.position.y, pose.pose.position.z], rec.p_ee_m)
    q = pose.pose.orientation
    np.testing.assert_allclose(np.abs([q.w, q.x, q.y, q.z]), np.abs(rec.quat_ee_wxyz), atol=1e-12)
    assert pose.frame_id == "pelvis"
    tf = by_topic["/tf"][k][1]
    frames = {t.child_frame_id: t for t in tf.transforms}
    assert "left_wrist_yaw_link" in frames and "pelvis" not in frames
    t_ee = frames["left_wrist_yaw_link"].translation
    np.testing.assert_allclose([t_ee.x, t_ee.y, t_ee.z], rec.p_ee_m, atol=1e-9)  # EE = wrist yaw origin
    events = [d for _, d in by_topic["/events"]]
    assert "joint_velocity" in events[1].message and events[1].level == 4  # foxglove LogLevel ERROR
    assert by_topic["/events"][1][0].log_time - start_ns == round(150 * DT_S * 1e9)
    res = by_topic["/result"][0][1]
    assert res["status"] == "aborted" and res["final_position_error_m"] is None
    assert res["safety_events"][0]["value"] == 13.0


def test_archive_metadata_and_attachments(archive):
    path, _, _ = archive
    _, _, attachments, metadata = _read_all(path)
    meta = {m.name: m.metadata for m in metadata}
    trial = meta["trial"]
    assert trial["trial_id"] == "t-200" and trial["controller"] == "policy"
    assert json.loads(trial["target"])["p_m"] == [0.25, 0.2, 0.1]
    assert trial["policy_sha256"] == "ab" * 32 and json.loads(trial["policy_card"]) == CARD
    model = embedded_model_path()
    assert trial["model_sha256"] == file_sha256(model)
    assert json.loads(trial["gains"]) == {"kp_nm_per_rad": 50.0, "kd_nm_s_per_rad": 1.5}
    assert json.loads(trial["settings"]) == {"backend": "synthetic"} and trial["software_version"]
    assert meta["result"]["status"] == "aborted"
    att = {a.name: a for a in attachments}
    assert att[model.name].data == model.read_bytes()
    assert json.loads(att["policy_card.json"].data) == CARD


def test_trial_meta_from_manager_dict_and_validation(tmp_path):
    d = {"trial_id": "m1", "archive_path": str(tmp_path / "m1.mcap"), "controller": "minjerk",
         "target": {"position_m": [0.2, 0.1, 0.0], "orientation_wxyz": [1, 0, 0, 0], "q_ik_rad": [0.0] * 7},
         "policy_sha256": None, "policy_card": None, "gains": {"kp_nm_per_rad": 50.0, "kd_nm_s_per_rad": 1.5},
         "settings": {"backend": "kinematic"}, "version": "9.9", "backend": "kinematic", "model_sha256": "x"}
    m = TrialMeta.from_mapping(d)
    assert m.archive_path == tmp_path / "m1.mcap" and m.software_version == "9.9"
    assert m.extra == {"backend": "kinematic"} and m.settings["q_ik_rad"] == [0.0] * 7
    with pytest.raises(TrialMetaError) as e:
        TrialMeta.from_mapping({**d, "target": {"position_m": [0, 0, 0], "orientation_wxyz": [2, 0, 0, 0]}})
    assert e.value.field_name == "target_quat_wxyz"
    with pytest.raises(TrialMetaError):
        TrialMeta.from_mapping({k: v for k, v in d.items() if k != "gains"})
    with pytest.raises(TrialMetaError):
        synthetic_meta("a/b", tmp_path / "x.mcap")


class _StalledHub(TelemetryHub):
    """A hub whose thread blocks on the first tick until ``gate`` is set."""

    def __init__(self, *a, **kw):
        self.gate = threading.Event()
        self.stalled = threading.Event()
        super().__init__(*a, **kw)

    def _tick(self, rec):
        self.stalled.set()
        self.gate.wait(10.0)
        super()._tick(rec)


def test_sink_never_blocks_and_counts_drops(arm, records, tmp_path):
    hub = _StalledHub(arm, queue_size=8)
    hub.begin_trial(synthetic_meta("full", tmp_path / "full.mcap"))
    assert hub.sink(records[0])
    assert hub.stalled.wait(5.0)  # the thread holds record 0 and waits
    accepted = sum(hub.sink(r) for r in records[1:9])
    assert accepted == 8  # the queue is now full
    call_s = []
    for r in records[9:109]:
        t = time.perf_counter()
        assert hub.sink(r) is False
        call_s.append(time.perf_counter() - t)
    assert hub.dropped_records == 100 and hub.stats.dropped_records == 100
    # A blocking put would hang until the gate opens (10 s); put_nowait returns at once.
    # Bounds are loose for a loaded, shared CI machine (one preemption is ~10 ms).
    assert np.median(call_s) < 1e-3 and max(call_s) < 0.1
    hub.gate.set()
    hub.end_trial({"status": "succeeded", "reason": "success", "ticks": 9})
    stats = hub.close()
    assert stats.queued_records == 9 and stats.trials_finished == 1 and stats.write_errors == 0
    with open(tmp_path / "full.mcap", "rb") as f:
        s = make_reader(f).get_summary()
    by_topic = {s.channels[c].topic: n for c, n in s.statistics.channel_message_counts.items()}
    assert by_topic["/joint_state"] == 9


def test_sequence_errors_are_recorded_not_raised(arm, records, tmp_path):
    hub = TelemetryHub(arm)
    hub.end_trial({"status": "succeeded"})  # no trial open
    hub.sink(records[0])  # orphan
    hub.begin_trial(synthetic_meta("a", tmp_path / "a.mcap"))
    hub.begin_trial(synthetic_meta("b", tmp_path / "b.mcap"))  # a is closed without result
    hub.end_trial({"status": "succeeded"})
    stats = hub.close()
    assert stats.orphan_records == 1 and stats.trials_started == 2 and stats.trials_finished == 1
    assert [type(e) for e in hub.errors] == [TrialSequenceError, TrialSequenceError]
    assert recover_archive(tmp_path / "a.mcap", tmp_path / "a2.mcap").complete


def test_recover_truncated_file(archive, tmp_path):
    path, stats, _ = archive
    data = path.read_bytes()
    full = recover_archive(path, tmp_path / "full.mcap")
    assert full.complete and full.messages == stats.written_messages and full.attachments == 2
    previous = -1
    for frac in (0.3, 0.6, 0.9, 0.999):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        rep = recover_archive(cut)
        assert rep.stop_reason and rep.output == tmp_path / f"cut{frac}.recovered.mcap"
        if frac == 0.999:  # cut in the summary section: the data section is whole
            assert rep.complete and rep.messages == full.messages
        else:
            assert not rep.complete and previous <= rep.messages < full.messages
        previous = rep.messages
        with open(rep.output, "rb") as f:  # a valid, indexed MCAP
            reader = make_reader(f)
            assert reader.get_summary().statistics.message_count == rep.messages
            assert sum(1 for _ in reader.iter_messages()) == rep.messages
            assert [m.name for m in reader.iter_metadata()][0] == "trial"
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ArchiveRecoveryError):
        recover_archive(bad)
    with pytest.raises(ArchiveRecoveryError):
        recover_archive(path, path)


def test_cli_archive_recover(archive, tmp_path, capsys):
    from cli.main import main

    path, _, _ = archive
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "out.mcap"
    assert main(["archive", "recover", str(cut), "--out", str(out)]) == 0
    assert out.is_file() and "truncated" in capsys.readouterr().out
    assert main(["archive", "recover", str(tmp_path / "missing.mcap")]) == 2


#: Ticks the killed writer hands over before the kill [ticks] (~3 s at 100 Hz).
KILL_AFTER_TICK = 287
#: The task's bound on data lost to a SIGKILL [s].
MAX_LOSS_S = 1.0


def test_sigkill_loses_under_one_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, str(REPO / "tests" / "telemetry_helpers.py"), str(path), "400"],
                            stdout=subprocess.PIPE, text=True, cwd=REPO)
    last = -1
    try:
        for line in proc.stdout:
            if line.startswith("tick "):
                last = int(line.split()[1])
                if last >= KILL_AFTER_TICK:
                    os.kill(proc.pid, signal.SIGKILL)
                    break
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL and last == KILL_AFTER_TICK
    rep = recover_archive(path, tmp_path / "rec.mcap")
    assert not rep.complete and rep.attachments == 2 and rep.metadata == 1
    with open(rep.output, "rb") as f:
        ticks = [m.sequence for _, _, m in make_reader(f).iter_messages(topics=["/joint_state"])]
    assert ticks == list(range(len(ticks)))  # every tick up to the loss, none missing
    loss_s = (last - ticks[-1]) * DT_S
    assert 0.0 <= loss_s < MAX_LOSS_S, f"lost {loss_s:.2f} s"
    assert rep.last_t_s is not None and last * DT_S - rep.last_t_s < MAX_LOSS_S


def test_rerun_rrd_output(arm, records, tmp_path):
    from rerun.chunk import RrdReader

    from telemetry.rerun_sink import RerunSink

    hub = TelemetryHub(arm, rerun=RerunSink(rrd_dir=tmp_path / "rrd"))
    assert hub.rerun_url is None  # not serving
    hub.begin_trial(synthetic_meta("rr-1", tmp_path / "rr-1.mcap"))
    for r in records[:60]:
        hub.sink(r)
    hub.end_trial({"status": "aborted", "reason": "joint_velocity", "safety_events": [SAFETY_EVENT]})
    stats = hub.close()
    assert stats.write_errors == 0 and stats.rerun_rows == 60
    rrd = tmp_path / "rrd" / "rr-1.rrd"
    assert rrd.stat().st_size > 0
    reader = RrdReader(rrd)
    assert [s.recording_id for s in reader.recordings()] == ["rr-1"] and reader.blueprints()
    rows: dict[str, int] = {}
    for c in reader.stream().to_chunks():
        if not c.is_static:
            rows[c.entity_path] = rows.get(c.entity_path, 0) + c.num_rows
    for path in ("/joints/q", "/joints/dq", "/joints/tau", "/commands/q_target", "/power/terms", "/energy/cumulative",
                 "/world/ee", "/world/constellation/current", "/world/arm/left_elbow_link", "/world/skeleton"):
        assert rows.get(path) == 60, path
    assert rows["/events"] == 3  # start, safety event, end


def test_live_rerun_streams_every_trial_into_one_recording_with_a_tick_count_across_trials(arm, records, tmp_path):
    """The live server gets one long-lived recording (bounded memory: rerun never drops
    static data, so a recording per trial grew without bound); the .rrd files stay per trial."""
    import socket

    from rerun.chunk import RrdReader

    from telemetry.rerun_sink import RerunSink

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sink = RerunSink(serve=True, grpc_port=port, rrd_dir=tmp_path / "rrd", server_memory_limit="8MiB")
    hub = TelemetryHub(arm, rerun=sink)
    assert hub.rerun_url is not None and str(port) in hub.rerun_url
    for i in range(3):
        hub.begin_trial(synthetic_meta(f"live-{i}", tmp_path / f"live-{i}.mcap"))
        for r in records[:40]:
            hub.sink(r)
        hub.end_trial({"status": "succeeded", "reason": "success", "safety_events": []})
    assert hub.wait_idle(10.0)
    assert sink._live_tick_base == 3 * 41  # the live tick timeline runs on across trials
    stats = hub.close()
    assert stats.write_errors == 0 and stats.rerun_rows == 120
    for i in range(3):
        reader = RrdReader(tmp_path / "rrd" / f"live-{i}.rrd")
        assert [r.recording_id for r in reader.recordings()] == [f"live-{i}"]
