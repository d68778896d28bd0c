"""Interleavings of /stop, /reset, /reach, /cancel, /scene and /engage (issue 25).

The safety invariants, whatever order requests from several clients land in:

- **nothing moves while faulted**: a tick that begins with a fault latched writes no
  command that moves the arm (the kinematic backend follows the commanded joint speed
  exactly, so "moves" is any change of q, compared exactly);
- **nothing admitted before a fault runs after it**: no reach starts in a tick that began
  after a fault that latched after the reach's request (whether reset by then or not; a
  fault that latches during the starting tick itself is that tick's first check);
- **at most one trial runs**, and after a stop and a reset no record is left queued or
  running (every ``?wait=true`` caller gets a final record).

Two parts:

1. A seeded random scheduler drives a :class:`TrialManager` without its control thread
   (the scheduler ticks the controller manager itself on the simulated clock). A request
   in admission runs further operations *inside* its admission (and between its admission
   and its enqueueing), nested up to :data:`MAX_NESTING` deep: that is where the issue's
   races were. ``SEQUENCES`` sequences of up to ``OPS_PER_SEQUENCE`` operations.
2. Real HTTP: four client threads against a uvicorn server of a manager with its control
   thread (kinematic backend, lock-step clock), the invariants checked from the control
   thread's hooks.

The admission job is a stand-in (the target's IK is the configuration the target was made
from; no path check): what is tested is what the service does around admission.
"""

import concurrent.futures
import itertools
import random
import threading
import time
import warnings

import numpy as np
import pytest

warnings.filterwarnings("ignore", category=DeprecationWarning)

import service.trials  # noqa: E402
from arm import load_arm_model  # noqa: E402
from arm.kinematics import matrix_to_quat_wxyz  # noqa: E402
from safety.admission import AdmissionError  # noqa: E402
from service.admission_worker import admission_job  # noqa: E402
from service.scene import parse_obstacles  # noqa: E402
from service.settings import load_settings  # noqa: E402
from service.store import TERMINAL  # noqa: E402
from service.trials import ReachRequest, ServiceError, TrialManager  # noqa: E402
from tests.realtime_helpers import wait_until  # noqa: E402

ARM = load_arm_model()
#: Sequences of the scheduler part [-] (the issue: >= 1000 in CI within a minute).
SEQUENCES = 1000
#: Most operations per sequence [-] (each also runs nested ones while in admission).
OPS_PER_SEQUENCE = 10
#: Deepest nesting of operations inside an admission [-].
MAX_NESTING = 2
#: Wall-clock budget of the scheduler part [s] (the issue's minute, less the HTTP part's).
SCHEDULER_BUDGET_S = 45.0


def _targets(n: int, seed: int) -> list[tuple[np.ndarray, list, list]]:
    """(q, position, orientation) of ``n`` configurations inside the joint limits."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        q = rng.uniform(ARM.q_min_rad + 0.3 * (ARM.q_max_rad - ARM.q_min_rad),
                        ARM.q_max_rad - 0.3 * (ARM.q_max_rad - ARM.q_min_rad))
        p, R = ARM.fk(q)
        out.append((q, p.tolist(), matrix_to_quat_wxyz(R).tolist()))
    return out


TARGETS = _targets(8, seed=25)
Q_BY_POSITION = {tuple(np.round(p, 9)): q for q, p, _ in TARGETS}


def stand_in_admission(position_m, orientation_wxyz, frame, q_now_rad, controller=None, config=None,
                       obstacles=None, winding_c=None, casing_c=None, dq_now_rad_s=None, max_duration_s=None,
                       ik_seed_rad=None):
    """The admission job's answer for one of :data:`TARGETS` (1 in 8: rejected)."""
    from arm.kinematics import quat_wxyz_to_matrix

    q = Q_BY_POSITION[tuple(np.round(position_m, 9))]
    if position_m == TARGETS[-1][1]:
        return ("rejected", {"error": "unreachable", "message": "stand-in rejection"})
    R = quat_wxyz_to_matrix(np.asarray(orientation_wxyz, float))
    return ("ok", {"stand_in": True}, np.asarray(position_m, float), R, np.asarray(q, float), None)


class InlineAdmission:
    """The admission executor: runs the stand-in in the submitting thread, after
    ``during()`` (the scheduler's operations while this admission is in progress)."""

    def __init__(self, during=None) -> None:
        self.during = during

    def submit(self, fn, *args, **kwargs):
        fut = concurrent.futures.Future()
        if fn is admission_job:
            if self.during is not None:
                self.during()
            fn = stand_in_admission
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as exc:  # noqa: BLE001 - handed to the caller as the pool would
            fut.set_exception(exc)
        return fut

    def shutdown(self, **kwargs) -> None:
        pass


class Invariants:
    """Events in one global order and the three invariants, checked as they happen.

    ``request(req)`` is called when a client sends a reach; the manager's hooks report
    faults (the latch's listener), each reach's start and end, and every command written
    with whether its tick began with the latch set."""

    def __init__(self, m: TrialManager) -> None:
        self.m = m
        self._lock = threading.Lock()
        self._order = itertools.count()
        self.requested: dict[int, int] = {}  # id(ReachRequest) -> order at the request
        self.faults: list[int] = []  # order of every fault latched
        self.running: set[str] = set()
        self.started = self.ended = self.moving_writes = self.latched_writes = 0
        self.violations: list[str] = []
        self._tick_began_latched = False
        self._tick_began = -1  # the order at the latest tick's start
        m.latch.add_listener(lambda fault: self._fault())
        start, end = m.controller.on_reach_start, m.controller.on_reach_end
        m.controller.on_reach_start = lambda reach: (self._start(reach), start(reach))
        m.controller.on_reach_end = lambda reach, run: (self._end(reach), end(reach, run))
        be = m.backend
        read, write = be.read_state, be.write_command

        def read_state():  # a tick begins (the controller manager reads once per tick)
            with self._lock:
                self._tick_began = next(self._order)
            self._tick_began_latched = m.latch.active
            return read()

        def write_command(cmd):
            q0 = read().q_rad.copy()
            write(cmd)
            moved = not np.array_equal(read().q_rad, q0)
            self.moving_writes += moved
            if self._tick_began_latched:
                self.latched_writes += 1
                if moved:
                    self.violations.append(f"the arm moved in a tick that began faulted ({m.latch.reason})")

        be.read_state, be.write_command = read_state, write_command

    def request(self, req: ReachRequest) -> None:
        with self._lock:
            self.requested[id(req)] = next(self._order)

    def _fault(self) -> None:
        with self._lock:
            self.faults.append(next(self._order))

    def _start(self, reach) -> None:
        with self._lock:
            began = self._tick_began  # a fault that latches during the starting tick stops it there
            asked = self.requested.get(id(reach.payload.request))
            if asked is None:
                self.violations.append(f"{reach.trial_id} started without a request")
            elif any(asked < f < began for f in self.faults):
                self.violations.append(f"{reach.trial_id} started after a fault that latched after its request")
            if self.running:
                self.violations.append(f"{reach.trial_id} started while {sorted(self.running)} ran")
            self.running.add(reach.trial_id)
            self.started += 1

    def _end(self, reach) -> None:
        with self._lock:
            self.running.discard(reach.trial_id)
            self.ended += 1

    def check_records(self) -> None:
        """After a stop, a reset and the recorder's flush: nothing queued or running."""
        self.m.records.flush(10)
        counts = self.m.store.counts()
        left = {s: n for s, n in counts.items() if s not in TERMINAL and n}
        if left:
            self.violations.append(f"records left {left} after a stop and a reset")


def _request(rng: random.Random, **extra) -> ReachRequest:
    q, p, quat = TARGETS[rng.randrange(len(TARGETS))]
    return ReachRequest(p, quat, controller="minjerk", timeout_s=rng.choice([0.2, 0.5, 1.0]),
                        settle=rng.random() < 0.5, **extra)


def _obstacles(rng: random.Random) -> list[dict]:
    """0-2 spheres somewhere around the left arm's workspace (some close enough to trip
    the proximity guard when a reach heads for them)."""
    return [{"name": f"o{i}", "type": "sphere", "radius_m": rng.uniform(0.02, 0.08),
             "center_m": [rng.uniform(0.1, 0.45), rng.uniform(0.0, 0.45), rng.uniform(-0.1, 0.35)]}
            for i in range(rng.randrange(3))]


class Scheduler:
    """Seeded random operations on a manager without its control thread (see the module
    docstring); ``ops`` counts what ran, ``errors`` the refusals by error."""

    def __init__(self, m: TrialManager, inv: Invariants, seed: int) -> None:
        self.m, self.inv, self.rng = m, inv, random.Random(seed)
        self.depth = 0
        self.trials: list[str] = []
        self.ops: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        m._admission = InlineAdmission(during=self._nested)
        put = m.queue.put_nowait

        def put_nowait(job):  # between a reach's admission and its place in the queue
            self._nested()
            put(job)

        m.queue.put_nowait = put_nowait

    def _nested(self) -> None:
        if self.depth >= MAX_NESTING:
            return
        self.depth += 1
        try:
            for _ in range(self.rng.choice([0, 0, 1, 2])):
                self.op()
        finally:
            self.depth -= 1

    def tick(self, n: int) -> None:
        c = self.m.controller
        for _ in range(n):
            c.tick(c.loop.clock.now() + c.loop.config.dt_s if c.run_ is None else c.run_.deadline_s)

    def op(self) -> None:
        m, rng = self.m, self.rng
        name = rng.choices(["tick", "reach", "preempt", "dry_run", "stop", "reset", "cancel", "scene", "engage",
                            "release"], weights=[6, 5, 1, 1, 2, 2, 2, 1, 1, 1])[0]
        self.ops[name] = self.ops.get(name, 0) + 1
        try:
            if name == "tick":
                self.tick(rng.randrange(1, 25))
            elif name in ("reach", "preempt", "dry_run"):
                req = _request(rng, preempt=name == "preempt", dry_run=name == "dry_run")
                self.inv.request(req)
                body, _ = m.submit(req)
                if "trial_id" in body:
                    self.trials.append(body["trial_id"])
            elif name == "stop":
                m.stop()
            elif name == "reset":
                m.reset()
            elif name == "cancel" and self.trials:
                m.cancel(rng.choice(self.trials[-4:]))
            elif name == "scene":
                m.put_scene(parse_obstacles(_obstacles(rng)))
            elif name == "engage":
                m.request_engage()
            elif name == "release":
                m.request_release()
        except (ServiceError, AdmissionError) as exc:
            self.errors[exc.error] = self.errors.get(exc.error, 0) + 1

    def sequence(self) -> None:
        for _ in range(self.rng.randrange(1, OPS_PER_SEQUENCE + 1)):
            self.op()
        # the end of every sequence: stop, let the stop land, reset, tick: a clean state
        self.m.stop()
        self.tick(2)
        self.m.reset()
        self.tick(2)
        self.m.put_scene([])
        self.trials.clear()
        self.inv.check_records()


@pytest.fixture()
def manager(tmp_path, monkeypatch):
    # no control thread answers the reset's wait for it to leave faulted: the scheduler ticks
    monkeypatch.setattr(service.trials, "RESET_SETTLE_S", 0.0)
    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False,
                                   backend="kinematic", queue_size=2))
    m._admission = InlineAdmission()
    m.start(control_thread=False)
    c = m.controller
    for _ in range(2):  # released -> holding (a simulator engages at its first tick)
        c.tick(c.loop.clock.now() + c.loop.config.dt_s)
    assert c.state.value == "holding"
    yield m
    m.close()


def test_random_interleavings_keep_the_safety_invariants(manager):
    m = manager
    inv = Invariants(m)
    sched = Scheduler(m, inv, seed=2025)
    t0 = time.monotonic()
    for i in range(SEQUENCES):
        sched.sequence()
        assert not inv.violations, (i, inv.violations[:5])
    elapsed_s = time.monotonic() - t0
    print(f"\n{SEQUENCES} sequences in {elapsed_s:.1f} s: ops {sched.ops}, refusals {sched.errors}, "
          f"started {inv.started}, faults {len(inv.faults)} {m.trips_by_reason}, "
          f"writes while faulted {inv.latched_writes}")
    assert elapsed_s < SCHEDULER_BUDGET_S
    # the sequences did reach the interesting places (else the invariants held vacuously)
    assert inv.started > 100 and inv.latched_writes > 1000 and inv.moving_writes > 1000
    assert sched.errors.get("fault_latched", 0) > 50
    assert len(inv.faults) > SEQUENCES  # a stop per sequence, and the random ones


def test_the_invariants_catch_a_reach_admitted_before_a_fault(manager):
    """The checker can fail: a job enqueued as the service did before issue 25 (admitted
    before a fault, queued after its purge, no fault generation to tell) starts after the
    reset, and is caught."""
    from policy_runtime.controllers import ReachTarget
    from service.requests import Job

    m = manager
    inv = Invariants(m)
    req = _request(random.Random(0))
    inv.request(req)
    _, _, p, R, q_ik, _ = stand_in_admission(req.position_m, req.orientation_wxyz, "pelvis", None)
    m.stop()
    m.reset()
    rec = m.store.create("queued", {"position_m": req.position_m}, "minjerk")
    m.queue.put_nowait(Job(rec.id, req, ReachTarget(p, R, q_ik, None), "minjerk",
                            fault_generation=m.latch.generation))
    Scheduler(m, inv, seed=0).tick(3)
    assert inv.started == 1 and inv.violations and "started after a fault" in inv.violations[0], \
        (inv.started, inv.violations, m.controller.state, m.latch.generation, inv.faults, inv.requested)


def test_a_reach_enqueued_as_a_stop_latches_is_aborted_at_once_not_left_queued(manager):
    """A stop that latches after a reach's admission checked the fault generation but before
    the reach is in the queue: the fault's sweep of the queue has already run. The reach must
    not wait, queued, for a reset (a ``?wait=true`` client would hang until the next reset:
    a CI run's 30 s read timeout in the HTTP interleaving test below); it is aborted for the
    fault at once, its end published, and it never starts."""
    m = manager
    inv = Invariants(m)
    put = m.queue.put_nowait

    def stop_then_put(job):  # the stop lands in the gap
        m.stop()
        put(job)

    m.queue.put_nowait = stop_then_put
    req = _request(random.Random(1))
    inv.request(req)
    out, created = m.submit(req)
    assert created and out["status"] == "queued"
    rec = m.wait(out["trial_id"], 2.0)  # the recorder thread writes the abort
    assert rec.status == "aborted" and rec.reason.startswith("fault_latched"), (rec.status, rec.reason)
    assert m.queue.qsize() == 0
    m.queue.put_nowait = put
    Scheduler(m, inv, seed=0).tick(3)
    m.reset()
    Scheduler(m, inv, seed=0).tick(3)
    assert inv.started == 0 and not inv.violations


def test_a_reach_enqueued_across_a_stop_and_reset_is_aborted_and_the_next_one_runs(manager):
    """The same gap holding a stop and a reset (another reach cannot enter it: enqueueing
    holds the submit lock): the reach admitted before the stop is aborted at once, though no
    fault is latched any more; the next reach, admitted after the reset, runs."""
    m = manager
    inv = Invariants(m)
    put = m.queue.put_nowait

    def stop_reset_then_put(job):
        m.stop()
        m.reset()
        put(job)

    m.queue.put_nowait = stop_reset_then_put
    rng = random.Random(2)
    req_a = _request(rng)
    inv.request(req_a)
    out_a, _ = m.submit(req_a)
    m.queue.put_nowait = put
    assert m.wait(out_a["trial_id"], 2.0).status == "aborted" and m.queue.qsize() == 0
    req_b = _request(rng)
    inv.request(req_b)
    out_b, _ = m.submit(req_b)
    assert m.get(out_b["trial_id"]).status == "queued" and m.queue.qsize() == 1
    Scheduler(m, inv, seed=0).tick(3)
    assert inv.started == 1 and not inv.violations


def test_the_invariants_catch_an_arm_that_moves_while_faulted(manager):
    """The checker can fail: a fault hold that commands a joint speed moves the kinematic
    arm, and the first such tick is caught."""
    from safety.clamp import PdCommand

    m = manager
    inv = Invariants(m)
    hold = m.controller._fault_hold_command

    def moving_hold():
        cmd = hold()
        return PdCommand(cmd.q_target_rad, np.full(7, 0.1), cmd.kp_nm_per_rad, cmd.kd_nm_s_per_rad, cmd.tau_ff_nm)

    m.controller._fault_hold_command = moving_hold
    m.stop()
    Scheduler(m, inv, seed=0).tick(3)
    assert inv.violations and "moved in a tick that began faulted" in inv.violations[0], inv.violations


# ------------------------------------------------------------------ real HTTP, threads
#: Client threads and operations each of the HTTP part [-].
HTTP_CLIENTS, HTTP_OPS = 4, 40


def test_http_clients_interleaving_keep_the_safety_invariants(tmp_path):
    import httpx
    import uvicorn

    from service.api import create_app

    m = TrialManager(load_settings(runs_dir=tmp_path / "runs", realtime=False, telemetry=False, rerun=False,
                                   backend="kinematic", queue_size=2))
    admission = InlineAdmission(during=lambda: time.sleep(random.random() * 0.005))
    m._admission = admission
    m.start()
    inv = Invariants(m)
    submit = m.submit

    def submit_seen(req, key=None):  # the request's order: when the service gets it
        inv.request(req)
        return submit(req, key)

    m.submit = submit_seen
    server = uvicorn.Server(uvicorn.Config(create_app(m), host="127.0.0.1", port=0, log_level="error"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    statuses: dict[int, int] = {}
    lock = threading.Lock()
    try:
        t_end = time.monotonic() + 10
        while not server.started and time.monotonic() < t_end:
            time.sleep(0.01)
        url = f"http://127.0.0.1:{server.servers[0].sockets[0].getsockname()[1]}"

        def client(seed: int) -> None:
            rng = random.Random(seed)
            mine: list[str] = []
            with httpx.Client(base_url=url, timeout=30) as c:
                for _ in range(HTTP_OPS):
                    op = rng.choices(["reach", "wait", "stop", "reset", "cancel", "scene", "engage"],
                                     weights=[5, 2, 2, 2, 2, 1, 1])[0]
                    if op in ("reach", "wait"):
                        q, p, quat = TARGETS[rng.randrange(len(TARGETS) - 1)]
                        r = c.post("/reach?wait=true" if op == "wait" else "/reach",
                                   json={"position": p, "orientation": quat, "controller": "minjerk",
                                         "timeout_s": 0.5})
                        if r.status_code in (200, 202):
                            mine.append(r.json().get("trial_id") or r.json().get("id"))
                    elif op == "stop":
                        r = c.post("/stop")
                    elif op == "reset":
                        r = c.post("/reset")
                    elif op == "cancel" and mine:
                        r = c.post(f"/trials/{rng.choice(mine)}/cancel")
                    elif op == "scene":
                        r = c.put("/scene", json={"obstacles": _obstacles(rng)})
                    else:
                        r = c.post("/engage")
                    with lock:
                        statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
                    assert r.status_code < 500, r.text

        with concurrent.futures.ThreadPoolExecutor(HTTP_CLIENTS) as pool:
            for f in [pool.submit(client, seed) for seed in range(HTTP_CLIENTS)]:
                f.result(timeout=120)
        with httpx.Client(base_url=url, timeout=30) as c:
            c.post("/stop")
            assert wait_until(lambda: m.running is None and m.controller.state.value == "faulted")
            assert c.post("/reset").status_code == 200
        assert wait_until(lambda: m.controller.state.value == "holding")
        inv.check_records()
    finally:
        server.should_exit = True
        th.join(10)
        m.close()
    print(f"\nHTTP: {sum(statuses.values())} requests, statuses {statuses}, started {inv.started}, "
          f"faults {len(inv.faults)}, writes while faulted {inv.latched_writes}")
    assert not inv.violations, inv.violations[:5]
    assert inv.started > 0 and inv.latched_writes > 0 and statuses.get(409, 0) > 0


