"""Run every benchmark in this folder, each in its own process, printing their numbers."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
#: Per-benchmark wall-clock limit [s].
TIMEOUT_S = 900


def main() -> int:
    failed: list[str] = []
    for path in sorted(HERE.glob("bench_*.py")):
        print(f"\n=== {path.name}", flush=True)
        try:
            r = subprocess.run([sys.executable, str(path)], cwd=HERE.parent, timeout=TIMEOUT_S)
            if r.returncode != 0:
                failed.append(path.name)
        except subprocess.TimeoutExpired:
            print(f"{path.name} timed out after {TIMEOUT_S} s", flush=True)
            failed.append(path.name)
    if failed:
        print(f"\nfailed: {', '.join(failed)}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
