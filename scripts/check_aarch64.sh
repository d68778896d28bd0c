#!/usr/bin/env bash
# The aarch64 (robot PC) check, rerunnable (issue 24, item 6).
#
# Builds an emulated Debian bookworm arm64 root (debootstrap + qemu-user through binfmt_misc,
# QEMU_CPU=neoverse-n1: the closest model qemu has to the Jetson Orin's Cortex-A78AE, both
# ARMv8.2 with dot product and atomics), installs the wheel of the committed tree (HEAD) into
# a venv there WITHOUT torch and SB3 (the robot install), and runs inside it
#   a) g1reach check --json          (the start-up self-checks with their margins)
#   b) g1reach eval --controller policy --backend kinematic --episodes 20 --seed 2026 --json
#   c) g1reach serve (kinematic backend, no telemetry, no rerun) on a loopback port and
#      POST /reach {"dry_run": true} for a fixed set of targets
# then runs the same on this x86 host (.venv of `make install`, with PYTHONPATH on the same
# HEAD tree so that both sides run the same code, whatever the work tree holds) and compares:
#   check:  every check passes on both sides
#   eval:   success rate and step counts exactly, energies within EVAL_REL_TOL relative
#   reach:  HTTP status and error code exactly; IK solution within IK_TOL_RAD, the planned
#           path's step count and status exactly, its clearance within CLEARANCE_TOL_M
# prints one verdict line, writes results/aarch64/last_run.json (+ .txt) and exits 1 on a
# mismatch or when a check/eval/serve fails on either side (2: the environment could not
# be built).
#
# Needs root on a Debian/Ubuntu x86_64 host, the Debian mirror and PyPI (nothing else).
# First run ~9 min on this 2-core VM (debootstrap 3.7 min, pip under emulation 3.9 min, the
# runs 1.5 min; the issue saw ~17 min on a slower one); a rerun skips what is done:
# debootstrap (marker file), the venv (stamp: hash of the wheel's contents and the
# constraints), ~1.5 min in all.  Not part of CI (too slow).
#
# Environment (defaults):
#   G1REACH_ARM64_ROOT=/var/tmp/g1reach-arm64        the chroot (outside the repo)
#   G1REACH_ARM64_WORK=/var/tmp/g1reach-arm64-work   logs, wheel, per-side outputs
#   G1REACH_ARM64_RESULTS=<repo>/results/aarch64/last_run.json   ("" : do not write)
#   G1REACH_ARM64_MIRROR=http://deb.debian.org/debian
#   QEMU_CPU=neoverse-n1     (cortex-a72 is ARMv8.0: too old for the robot, and torch dies on it)
#   HOST_VENV=<repo>/.venv
#   NICE=10                  niceness of the long steps (shared machine)
#   G1REACH_ARM64_REBUILD=1  delete the chroot and start over
# Usage: scripts/check_aarch64.sh [--compare-only]   (--compare-only: compare the outputs of
#        the last run again, e.g. after editing a tolerance; builds and runs nothing)
set -euo pipefail
COMPARE_ONLY=0
case "${1:-}" in
    --compare-only) COMPARE_ONLY=1 ;;
    "") ;;
    *) echo "usage: $0 [--compare-only]" >&2; exit 2 ;;
esac

REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
ROOT=${G1REACH_ARM64_ROOT:-/var/tmp/g1reach-arm64}
WORK=${G1REACH_ARM64_WORK:-/var/tmp/g1reach-arm64-work}
RESULTS=${G1REACH_ARM64_RESULTS-$REPO/results/aarch64/last_run.json}
MIRROR=${G1REACH_ARM64_MIRROR:-http://deb.debian.org/debian}
SUITE=bookworm
export QEMU_CPU=${QEMU_CPU:-neoverse-n1}
HOST_VENV=${HOST_VENV:-$REPO/.venv}
NICE=${NICE:-10}
CVENV=/opt/g1reach-venv          # the venv, inside the chroot
CRUN=/tmp/g1reach-check          # working directory of the runs, inside the chroot
EPISODES=20 SEED=2026
HOST_PORT=18761 ARM_PORT=18762
# Tolerances (why: see the README section "aarch64 (robot PC) check")
EVAL_REL_TOL=1e-6       # energies: measured 2e-16 (float64 actor), 1e-9 with the float32 one; a changed step is >1e-3
IK_TOL_RAD=1e-6         # IK joint solution: measured 2.7e-11 rad; 1e-6 rad ~ 1 um at the hand
CLEARANCE_TOL_M=1e-6    # planned path's minimum clearance (same path => same distances)

DEB_PACKAGES=python3,python3-venv,libgomp1,ca-certificates   # libgomp1: pin's wheel needs it

say() { printf '[check_aarch64 %s] %s\n' "$(date -u +%H:%M:%S)" "$*" >&2; }
die() { say "ERROR: $*"; exit 2; }
[ "$(id -u)" = 0 ] || die "needs root (debootstrap, chroot, mounts)"
[ "$(uname -m)" = x86_64 ] || die "this compares an emulated arm64 against an x86_64 host"
mkdir -p "$WORK/log" "$WORK/host" "$WORK/arm64"
PHASES="$WORK/phases.tsv"
if [ $COMPARE_ONLY = 0 ]; then
: > "$PHASES"
phase_t0=0 phase_name=
phase() {  # phase NAME: close the previous phase, open NAME
    local now; now=$(date +%s)
    [ -n "$phase_name" ] && printf '%s\t%s\t%s\n' "$phase_name" $((now - phase_t0)) "${phase_note:-}" >> "$PHASES"
    phase_name=$1 phase_t0=$now phase_note=
    [ -n "$1" ] && say "== $1"
    return 0
}

# ------------------------------------------------------------------ host tools + binfmt
phase host_tools
need=()
command -v debootstrap >/dev/null || need+=(debootstrap)
[ -x /usr/bin/qemu-aarch64-static ] || need+=(qemu-user-static)
command -v update-binfmts >/dev/null || need+=(binfmt-support)
if [ ${#need[@]} -gt 0 ]; then
    say "installing ${need[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi
QEMU_VERSION=$(qemu-aarch64-static --version | head -1)
# binfmt_misc: the kernel runs every aarch64 ELF of the chroot through qemu (children too:
# dpkg's scripts, pip's subprocesses, uvicorn).  Without it, qemu-user can run one process
# (chroot ROOT /usr/bin/qemu-aarch64-static /bin/bash) but not what that process execs.
mountpoint -q /proc/sys/fs/binfmt_misc || mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc 2>/dev/null || true
update-binfmts --enable qemu-aarch64 >/dev/null 2>&1 || true
BINFMT=no
if grep -qs '^enabled' /proc/sys/fs/binfmt_misc/qemu-aarch64; then
    BINFMT=yes
fi
if [ $BINFMT = no ]; then
    die "binfmt_misc has no enabled qemu-aarch64 entry (mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc; update-binfmts --enable qemu-aarch64).
    Without it only single processes run (chroot $ROOT /usr/bin/qemu-aarch64-static -cpu $QEMU_CPU /bin/bash):
    debootstrap's second stage and pip exec children and fail; this script needs binfmt."
fi
say "qemu: $QEMU_VERSION, binfmt: $BINFMT, QEMU_CPU=$QEMU_CPU"

# ------------------------------------------------------------------ debootstrap
phase debootstrap
umount_all() {  # the chroot's mounts, innermost first (also those a killed run left)
    local m
    for m in proc/cpuinfo dev/pts dev proc; do
        if mountpoint -q "$ROOT/$m"; then umount "$ROOT/$m" 2>/dev/null || umount -l "$ROOT/$m" 2>/dev/null || true; fi
    done
}
umount_all
if [ "${G1REACH_ARM64_REBUILD:-0}" = 1 ] && [ -d "$ROOT" ]; then
    rm -rf --one-file-system "$ROOT"
fi
if [ -f "$ROOT/.g1reach-debootstrap-done" ]; then
    phase_note=skipped
    say "chroot $ROOT present (delete it or G1REACH_ARM64_REBUILD=1 to rebuild)"
else
    [ -d "$ROOT" ] && [ -n "$(ls -A "$ROOT" 2>/dev/null)" ] && { say "half-built chroot: removing"; rm -rf --one-file-system "$ROOT"; }
    say "debootstrap $SUITE arm64 -> $ROOT (log $WORK/log/debootstrap.log, ~5 min)"
    nice -n "$NICE" debootstrap --arch=arm64 --variant=minbase --include="$DEB_PACKAGES" \
        "$SUITE" "$ROOT" "$MIRROR" > "$WORK/log/debootstrap.log" 2>&1 \
        || { tail -20 "$WORK/log/debootstrap.log" >&2; die "debootstrap failed"; }
    touch "$ROOT/.g1reach-debootstrap-done"
fi
# a binfmt entry without the F flag (qemu opened at exec time) needs qemu inside the chroot
grep -qs '^flags:.*F' /proc/sys/fs/binfmt_misc/qemu-aarch64 || cp /usr/bin/qemu-aarch64-static "$ROOT/usr/bin/"

# ------------------------------------------------------------------ mounts, certs, cpuinfo
phase chroot_setup
# /proc/cpuinfo: qemu 7.2 shows the host's x86 one; bind an aarch64 one (Neoverse-N1, as
# QEMU_CPU) so that nothing that reads it sees x86 (torch segfaults on import otherwise;
# numpy and OpenBLAS take the CPU from HWCAP / MIDR_EL1, which qemu emulates).
ncpu=$(nproc)
{
    for ((i = 0; i < ncpu; i++)); do
        printf 'processor\t: %d\nBogoMIPS\t: 50.00\n' "$i"
        printf 'Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp ssbs\n'
        printf 'CPU implementer\t: 0x41\nCPU architecture: 8\nCPU variant\t: 0x4\nCPU part\t: 0xd0c\nCPU revision\t: 1\n\n'
    done
} > "$ROOT/etc/g1reach-fake-cpuinfo"
mountpoint -q "$ROOT/proc" || mount -t proc proc "$ROOT/proc"
mountpoint -q "$ROOT/dev" || mount --bind /dev "$ROOT/dev"
mountpoint -q "$ROOT/dev/pts" || mount --bind /dev/pts "$ROOT/dev/pts" 2>/dev/null || true
mountpoint -q "$ROOT/proc/cpuinfo" || mount --bind "$ROOT/etc/g1reach-fake-cpuinfo" "$ROOT/proc/cpuinfo"
SERVE_PGIDS=()
cleanup() {
    for g in "${SERVE_PGIDS[@]}"; do kill -- "-$g" 2>/dev/null || true; done
    umount_all
}
trap cleanup EXIT
# pip in the chroot: plain PyPI, with the host's CA bundle (a TLS proxy may sit in between);
# not the host's pip config: its find-links / local indexes hold x86 wheels only.
cp /etc/ssl/certs/ca-certificates.crt "$ROOT/etc/ssl/g1reach-host-ca.crt"
cp /etc/resolv.conf "$ROOT/etc/resolv.conf" 2>/dev/null || true
mkdir -p "$ROOT$CRUN"
# in_chroot CMD...: run an aarch64 command in the chroot with a clean environment
chroot_cmd=(chroot "$ROOT" /usr/bin/env -i HOME=/root LANG=C.UTF-8 PATH="$CVENV/bin:/usr/sbin:/usr/bin:/sbin:/bin"
            QEMU_CPU="$QEMU_CPU" PIP_CERT=/etc/ssl/g1reach-host-ca.crt PIP_DEFAULT_TIMEOUT=180
            PIP_DISABLE_PIP_VERSION_CHECK=1)
in_chroot() { "${chroot_cmd[@]}" "$@"; }
[ "$(in_chroot /usr/bin/uname -m)" = aarch64 ] || die "the chroot does not run aarch64"
DEBIAN_VERSION=$(cat "$ROOT/etc/debian_version")
CPY_VERSION=$(in_chroot /usr/bin/python3 -c 'import platform; print(platform.python_version())')
say "chroot: Debian $DEBIAN_VERSION, Python $CPY_VERSION"

# ------------------------------------------------------------------ wheel (host, from HEAD)
phase wheel
COMMIT=$(git -C "$REPO" rev-parse HEAD)
rm -rf "$WORK/src" "$WORK/wheel"; mkdir -p "$WORK/src" "$WORK/wheel"
git -C "$REPO" archive HEAD | tar -x -C "$WORK/src"     # the committed tree: no stale build/, no local edits
(cd "$WORK/src" && nice -n "$NICE" "$HOST_VENV/bin/python" -m pip wheel -q --no-deps --no-build-isolation -w "$WORK/wheel" . ) \
    > "$WORK/log/wheel.log" 2>&1 || { cat "$WORK/log/wheel.log" >&2; die "wheel build failed"; }
WHEEL=$(ls "$WORK"/wheel/g1reach-*.whl)
# constraints: requirements.lock's pins (they constrain, they install nothing: torch, SB3
# and the test tools stay out unless the core dependencies name them)
grep -E '^[A-Za-z0-9]' "$REPO/requirements.lock" > "$WORK/constraints.txt"
mkdir -p "$ROOT/tmp/g1reach-wheel"; rm -f "$ROOT"/tmp/g1reach-wheel/*
cp "$WHEEL" "$WORK/constraints.txt" "$ROOT/tmp/g1reach-wheel/"
CWHEEL=/tmp/g1reach-wheel/$(basename "$WHEEL")
say "wheel $(basename "$WHEEL") of $COMMIT"

# ------------------------------------------------------------------ venv + pip (emulated)
phase pip_install
# stamp: the wheel's contents (not its zip timestamps, which change per build) + the constraints
stamp=$( { python3 -c 'import hashlib, sys, zipfile
z = zipfile.ZipFile(sys.argv[1]); h = hashlib.sha256()
for n in sorted(z.namelist()): h.update(n.encode() + b"\0" + z.read(n))
print(h.hexdigest())' "$WHEEL"; cat "$WORK/constraints.txt"; } | sha256sum | cut -c1-16)
if [ "$(cat "$ROOT$CVENV/.g1reach-stamp" 2>/dev/null)" = "$stamp" ]; then
    phase_note=skipped
    say "venv current (stamp $stamp)"
else
    [ -x "$ROOT$CVENV/bin/python" ] || in_chroot /usr/bin/python3 -m venv "$CVENV"
    say "pip install into $CVENV (log $WORK/log/pip.log; ~4 min the first time under emulation)"
    {
        in_chroot nice -n "$NICE" pip install -q --upgrade pip
        in_chroot nice -n "$NICE" pip install --constraint /tmp/g1reach-wheel/constraints.txt "$CWHEEL"
        in_chroot nice -n "$NICE" pip install --no-deps --force-reinstall "$CWHEEL"
    } > "$WORK/log/pip.log" 2>&1 || { tail -30 "$WORK/log/pip.log" >&2; die "pip install in the chroot failed"; }
    echo "$stamp" > "$ROOT$CVENV/.g1reach-stamp"
fi
in_chroot pip freeze > "$WORK/arm64/pip_freeze.txt"
if grep -qiE '^(torch|stable.baselines3|nvidia-)' "$WORK/arm64/pip_freeze.txt"; then
    TORCH_IN_ARM64=yes; say "WARNING: torch/SB3/CUDA wheels came in with the core dependencies"
else
    TORCH_IN_ARM64=no
fi
VENV_MB=$(du -sm "$ROOT$CVENV" | cut -f1)
say "venv ${VENV_MB} MB, torch installed: $TORCH_IN_ARM64"

# ------------------------------------------------------------------ the probes
# cpu.py: what the numerics libraries see (numpy's SIMD features, OpenBLAS's kernel)
cat > "$WORK/cpu.py" <<'EOF'
import ctypes, glob, json, os, platform, sys
import numpy as np
out = {"machine": platform.machine(), "python": platform.python_version(), "numpy": np.__version__}
try:
    from numpy._core._multiarray_umath import __cpu_features__ as f
    out["numpy_cpu_features"] = sorted(k for k, v in f.items() if v)
except Exception as e:  # noqa: BLE001
    out["numpy_cpu_features"] = repr(e)
for lib in glob.glob(os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "libscipy_openblas*.so")):
    try:
        fn = ctypes.CDLL(lib).scipy_openblas_get_corename64_
        fn.restype = ctypes.c_char_p
        out["openblas_core"] = fn().decode()
    except Exception as e:  # noqa: BLE001
        out["openblas_core"] = repr(e)
json.dump(out, open(sys.argv[1], "w"), indent=1)
EOF
# reach.py PORT OUT: wait for /ready, POST the dry-run targets, write the answers
cat > "$WORK/reach.py" <<'EOF'
import json, sys, time, urllib.error, urllib.request
port, out = int(sys.argv[1]), sys.argv[2]
base = f"http://127.0.0.1:{port}"
TARGETS = [  # (name, position [m] pelvis, quaternion wxyz): 4 admitted, 4 refused (on x86)
    ("front_mid", [0.30, 0.25, 0.20], [1.0, 0.0, 0.0, 0.0]),
    ("front_mid_flipped", [0.30, 0.25, 0.20], [0.0, 1.0, 0.0, 0.0]),
    ("side_high_yaw45", [0.25, 0.35, 0.30], [0.9238795, 0.0, 0.0, 0.3826834]),
    ("low_inner", [0.25, 0.30, 0.10], [1.0, 0.0, 0.0, 0.0]),
    ("low_pitched", [0.20, 0.25, 0.05], [0.7071068, 0.0, -0.7071068, 0.0]),   # unreachable_orientation
    ("front_low", [0.35, 0.20, 0.05], [1.0, 0.0, 0.0, 0.0]),                 # unreachable
    ("beyond_envelope_x", [0.90, 0.25, 0.20], [1.0, 0.0, 0.0, 0.0]),         # outside_envelope
    ("too_close_x", [0.07, 0.20, 0.20], [1.0, 0.0, 0.0, 0.0]),               # outside_envelope (x_min)
]
t0 = time.time()
while True:
    try:
        with urllib.request.urlopen(base + "/ready", timeout=10) as r:
            if json.load(r).get("ready"):
                break
    except (urllib.error.URLError, ConnectionError, OSError):
        pass
    if time.time() - t0 > 900:
        sys.exit("service not ready after 900 s")
    time.sleep(1.0)
ready_s = time.time() - t0
res = {"ready_after_s": round(ready_s, 1), "targets": []}
for name, p, q in TARGETS:
    body = json.dumps({"position": p, "orientation": q, "dry_run": True}).encode()
    req = urllib.request.Request(base + "/reach", body, {"Content-Type": "application/json"})
    t1 = time.time()
    try:
        with urllib.request.urlopen(req, timeout=600) as r:
            code, ans = r.status, json.load(r)
    except urllib.error.HTTPError as e:
        code, ans = e.code, json.load(e)
    res["targets"].append({"name": name, "position_m": p, "orientation_wxyz": q, "http": code,
                           "answer_s": round(time.time() - t1, 2), "answer": ans})
json.dump(res, open(out, "w"), indent=1)
EOF
cp "$WORK/cpu.py" "$ROOT$CRUN/cpu.py"

# run_side SIDE PORT: the three checks on one side; outputs in $WORK/SIDE (host) or chroot
run_side() {
    local side=$1 port=$2 dir pre t rc
    if [ "$side" = host ]; then
        dir=$WORK/host; pre=(env PYTHONPATH="$WORK/src" PATH="$HOST_VENV/bin:$PATH")   # HEAD's code, the venv's packages
        rm -rf "$dir/run"; mkdir -p "$dir/run"; cd "$dir/run"
    else
        dir=$WORK/arm64; pre=("${chroot_cmd[@]}")
        rm -rf "$ROOT$CRUN/run" "$ROOT$CRUN"/*.json; mkdir -p "$ROOT$CRUN/run"
    fi
    rm -f "$dir"/*.json "$dir"/*.rc   # never compare a previous run's answers
    # a) self-checks
    phase "${side}_check"
    if [ "$side" = host ]; then
        t=$(date +%s); "${pre[@]}" nice -n "$NICE" g1reach check --json "$dir/check.json" > "$dir/check.log" 2>&1; rc=$?
    else
        t=$(date +%s); "${pre[@]}" /bin/sh -c "cd $CRUN/run && nice -n $NICE g1reach check --json $CRUN/check.json" > "$dir/check.log" 2>&1; rc=$?
        cp "$ROOT$CRUN/check.json" "$dir/check.json" 2>/dev/null || true
    fi
    echo "$rc" > "$dir/check.rc"; say "$side check: rc=$rc ($(( $(date +%s) - t )) s)"
    # b) eval
    phase "${side}_eval"
    local evargs="eval --controller policy --backend kinematic --episodes $EPISODES --seed $SEED"
    if [ "$side" = host ]; then
        "${pre[@]}" nice -n "$NICE" g1reach $evargs --json "$dir/eval.json" > "$dir/eval.log" 2>&1; rc=$?
        "${pre[@]}" python "$WORK/cpu.py" "$dir/cpu.json" || true
    else
        "${pre[@]}" /bin/sh -c "cd $CRUN/run && nice -n $NICE g1reach $evargs --json $CRUN/eval.json" > "$dir/eval.log" 2>&1; rc=$?
        cp "$ROOT$CRUN/eval.json" "$dir/eval.json" 2>/dev/null || true
        "${pre[@]}" python "$CRUN/cpu.py" "$CRUN/cpu.json" && cp "$ROOT$CRUN/cpu.json" "$dir/cpu.json" || true
    fi
    echo "$rc" > "$dir/eval.rc"; say "$side eval: rc=$rc"
    # c) serve + dry-run reaches (the client runs on the host either way: same loopback)
    phase "${side}_reach"
    if python3 -c "import socket, sys; s = socket.socket(); s.settimeout(1); sys.exit(s.connect_ex(('127.0.0.1', $port)) != 0)"; then
        say "$side: port $port is taken by another process: no reach check"; echo 98 > "$dir/reach.rc"; cd "$WORK"; return
    fi
    local senv="G1REACH_BACKEND=kinematic G1REACH_TELEMETRY=false G1REACH_RERUN=false G1REACH_HOST=127.0.0.1 G1REACH_PORT=$port"
    if [ "$side" = host ]; then
        setsid "${pre[@]}" $senv nice -n "$NICE" g1reach serve > "$dir/serve.log" 2>&1 &
    else
        setsid "${pre[@]}" $senv /bin/sh -c "cd $CRUN/run && exec nice -n $NICE g1reach serve" > "$dir/serve.log" 2>&1 &
    fi
    local spid=$!; SERVE_PGIDS+=("$spid")
    sleep 1
    python3 "$WORK/reach.py" "$port" "$dir/reach.json" > "$dir/reach.log" 2>&1 &
    local cpid=$!
    while kill -0 "$cpid" 2>/dev/null; do
        kill -0 "$spid" 2>/dev/null || { say "$side serve exited:"; tail -5 "$dir/serve.log" >&2; kill "$cpid" 2>/dev/null; break; }
        sleep 2
    done
    wait "$cpid"; rc=$?
    kill -- "-$spid" 2>/dev/null || true; wait "$spid" 2>/dev/null || true
    echo "$rc" > "$dir/reach.rc"; say "$side reach: rc=$rc"
    cd "$WORK"
}
set +e
run_side host "$HOST_PORT"
run_side arm64 "$ARM_PORT"
set -e

declare -p COMMIT QEMU_VERSION BINFMT DEBIAN_VERSION CPY_VERSION VENV_MB TORCH_IN_ARM64 > "$WORK/meta.env"
phase ""
else   # --compare-only
    [ -f "$WORK/meta.env" ] || die "no earlier run in $WORK"
    source "$WORK/meta.env"
fi

# ------------------------------------------------------------------ compare
export WORK RESULTS COMMIT QEMU_VERSION QEMU_CPU BINFMT DEBIAN_VERSION CPY_VERSION VENV_MB TORCH_IN_ARM64 \
       EVAL_REL_TOL IK_TOL_RAD CLEARANCE_TOL_M EPISODES SEED PHASES
set +e
python3 - <<'EOF'
import datetime, json, math, os, sys
W = os.environ["WORK"]
def load(side, name):
    try:
        with open(f"{W}/{side}/{name}.json") as f:
            return json.load(f)
    except (OSError, ValueError):
        return None
def rc(side, name):
    try:
        return int(open(f"{W}/{side}/{name}.rc").read())
    except (OSError, ValueError):
        return None
rel_tol, ik_tol, cl_tol = (float(os.environ[k]) for k in ("EVAL_REL_TOL", "IK_TOL_RAD", "CLEARANCE_TOL_M"))
problems = []
out = {"date_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
       "commit": os.environ["COMMIT"],
       "arm64": {"emulation": f'{os.environ["QEMU_VERSION"]}, QEMU_CPU={os.environ["QEMU_CPU"]}, binfmt={os.environ["BINFMT"]}',
                 "debian": os.environ["DEBIAN_VERSION"], "python": os.environ["CPY_VERSION"],
                 "venv_mb": int(os.environ["VENV_MB"]), "torch_installed": os.environ["TORCH_IN_ARM64"] == "yes",
                 "cpu": load("arm64", "cpu")},
       "host": {"cpu": load("host", "cpu")},
       "tolerances": {"eval_energy_rel": rel_tol, "ik_solution_rad": ik_tol, "min_clearance_m": cl_tol},
       "phases_s": {}}
for line in open(os.environ["PHASES"]):
    name, s, note = (line.rstrip("\n").split("\t") + [""])[:3]
    out["phases_s"][name] = int(s) if not note else f"{s} ({note})"

# a) self-checks
def checks(doc):
    """`g1reach check --json`'s checks as {"<artifact file>: <check>": {...}}."""
    if not isinstance(doc, dict):
        return {}
    return {f'{os.path.basename(str(c.get("artifact", "")))}: {c.get("name")}': c for c in doc.get("checks", [])}
ck = {}
for side in ("host", "arm64"):
    doc, r = load(side, "check"), rc(side, "check")
    cs = checks(doc)
    ok = r == 0 and bool(cs) and doc.get("passed") is True and all(c.get("passed") for c in cs.values())
    ck[side] = {"rc": r, "passed": ok, "machine": (doc or {}).get("machine"),
                "checks": {n: {"max_abs_diff": c.get("max_abs_diff"), "tolerance": c.get("tolerance"),
                               "margin": c.get("margin"), "passed": c.get("passed")} for n, c in cs.items()}}
    if not ok:
        problems.append(f"{side}: g1reach check failed (rc {r})")
out["check"] = ck

# b) eval
ev = {"episodes": int(os.environ["EPISODES"]), "seed": int(os.environ["SEED"])}
eh, ea = load("host", "eval"), load("arm64", "eval")
if eh is None or ea is None:
    problems.append(f"eval missing (host rc {rc('host', 'eval')}, arm64 rc {rc('arm64', 'eval')})")
else:
    rows = {}
    def num(d, path):
        for k in path.split("."):
            d = d[k]
        return d
    for key in ("success_rate", "steps.mean", "steps.median"):            # exact
        h, a = num(eh, key), num(ea, key)
        rows[key] = {"host": h, "arm64": a, "equal": h == a}
        if h != a:
            problems.append(f"eval {key}: host {h} != arm64 {a}")
    for key in ("energy_j.mean", "energy_j.std", "energy_absolute_j.mean", "final_position_error_m.mean"):
        h, a = num(eh, key), num(ea, key)
        r = abs(h - a) / max(abs(h), 1e-300)
        rows[key] = {"host": h, "arm64": a, "rel_diff": r, "within": r <= rel_tol}
        if not r <= rel_tol:
            problems.append(f"eval {key}: relative difference {r:.2e} > {rel_tol:g}")
    ev["metrics"] = rows
out["eval"] = ev

# c) dry-run reaches
rh, ra = load("host", "reach"), load("arm64", "reach")
rr = {}
if rh is None or ra is None:
    problems.append(f"reach missing (host rc {rc('host', 'reach')}, arm64 rc {rc('arm64', 'reach')})")
else:
    rr = {"ready_after_s": {"host": rh["ready_after_s"], "arm64": ra["ready_after_s"]}, "targets": []}
    for th, ta in zip(rh["targets"], ra["targets"]):
        hA, aA = th["answer"], ta["answer"]
        row = {"name": th["name"], "http": [th["http"], ta["http"]],
               "answer_s": [th["answer_s"], ta["answer_s"]]}
        def decision(t):
            a = t["answer"]
            return "admitted" if t["http"] == 200 and "admission" in a else a.get("error", f"http {t['http']}")
        row["decision"] = [decision(th), decision(ta)]
        if th["http"] != ta["http"] or row["decision"][0] != row["decision"][1]:
            problems.append(f"reach {th['name']}: host {row['decision'][0]} ({th['http']}) vs arm64 {row['decision'][1]} ({ta['http']})")
        if row["decision"][0] == "admitted" == row["decision"][1]:
            h, a = hA["admission"], aA["admission"]
            d = max(abs(x - y) for x, y in zip(h["ik_solution_rad"], a["ik_solution_rad"]))
            row["ik_max_abs_diff_rad"] = d
            row["ik_solution_rad_host"] = h["ik_solution_rad"]
            ph, pa = h.get("planned_path") or {}, a.get("planned_path") or {}
            row["planned_steps"] = [ph.get("steps"), pa.get("steps")]
            row["planned_status"] = [ph.get("status"), pa.get("status")]
            dc = abs((ph.get("min_clearance_m") or 0) - (pa.get("min_clearance_m") or 0))
            row["min_clearance_m"] = [ph.get("min_clearance_m"), pa.get("min_clearance_m")]
            if not d <= ik_tol:
                problems.append(f"reach {th['name']}: IK differs by {d:.2e} rad > {ik_tol:g}")
            if row["planned_steps"][0] != row["planned_steps"][1] or row["planned_status"][0] != row["planned_status"][1]:
                problems.append(f"reach {th['name']}: planned path {row['planned_steps']} {row['planned_status']}")
            if not dc <= cl_tol:
                problems.append(f"reach {th['name']}: clearance differs by {dc:.2e} m")
        rr["targets"].append(row)
out["reach"] = rr
out["problems"] = problems
out["verdict"] = "PASS" if not problems else "FAIL"

# print a summary (and keep it beside the JSON)
lines = []
def print(*a):
    lines.append(" ".join(str(x) for x in a))
    __builtins__.print(*a)
print("\n=== aarch64 check (commit %s) ===" % out["commit"][:10])
print("emulation:", out["arm64"]["emulation"], "| Debian", out["arm64"]["debian"], "| Python", out["arm64"]["python"],
      "| venv", out["arm64"]["venv_mb"], "MB, torch:", out["arm64"]["torch_installed"])
for side in ("host", "arm64"):
    c = out[side]["cpu"] or {}
    print(f"{side:6s} cpu: {c.get('machine')} openblas={c.get('openblas_core')} numpy features: "
          f"{' '.join(c.get('numpy_cpu_features', [])) if isinstance(c.get('numpy_cpu_features'), list) else c.get('numpy_cpu_features')}")
print("phases [s]:", ", ".join(f"{k} {v}" for k, v in out["phases_s"].items()))
print("a) check:")
names = sorted(set(ck["host"]["checks"]) | set(ck["arm64"]["checks"]))
for n in names:
    h, a = ck["host"]["checks"].get(n, {}), ck["arm64"]["checks"].get(n, {})
    fmt = lambda c: "-" if not c else f"{c.get('max_abs_diff'):.3g} (margin {'inf' if c.get('margin') is None else format(c.get('margin'), '.3g')})"
    print(f"   {n:52s} host {fmt(h):>26} arm64 {fmt(a):>26} tol {(h or a).get('tolerance')}")
print(f"   passed: host {ck['host']['passed']}, arm64 {ck['arm64']['passed']}")
print("b) eval:")
for k, v in ev.get("metrics", {}).items():
    print(f"   {k:30s} host {v['host']!r:>22} arm64 {v['arm64']!r:>22}", f"rel {v['rel_diff']:.1e}" if "rel_diff" in v else "")
print("c) dry-run reach (ready after host %s s, arm64 %s s):" % tuple(rr.get("ready_after_s", {}).get(s) for s in ("host", "arm64")))
for t in rr.get("targets", []):
    extra = (f" IK diff {t['ik_max_abs_diff_rad']:.1e} rad, steps {t['planned_steps']}"
             if "ik_max_abs_diff_rad" in t else "")
    print(f"   {t['name']:22s} {t['decision'][0]:>18s} / {t['decision'][1]:<18s}{extra}")
for p in problems:
    print("MISMATCH:", p)
res = os.environ.get("RESULTS")
if res:
    os.makedirs(os.path.dirname(res), exist_ok=True)
    with open(res, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    print("wrote", res, "and", os.path.splitext(res)[0] + ".txt")
print(f"VERDICT: {out['verdict']} (aarch64 {os.environ['QEMU_CPU']} vs x86 host: "
      f"{'same decisions and results within tolerance' if not problems else str(len(problems)) + ' mismatch(es)'})")
if res:
    with open(os.path.splitext(res)[0] + ".txt", "w") as f:
        f.write("\n".join(lines).strip() + "\n")
sys.exit(0 if not problems else 1)
EOF
status=$?
exit $status
