"""Where a campaign report's trials come from: a directory of archives, the service's ``GET /trials`` JSON or a campaign directory; the energy reference distribution."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np


from analysis.constants import CAMPAIGN_TRIALS_FILE, ENERGY_PERCENTILES
from analysis.errors import CampaignSourceError, ReferenceDistributionError
from analysis.stats import as_float, finite_values


# ------------------------------------------------------------------ campaign sources
@dataclass
class Entry:
    trial_id: str
    record: dict | None = None
    archive: Path | None = None
    campaign: dict | None = None


def read_jsonl(path: Path) -> list[dict]:
    """JSON lines of ``path``; a last line cut by a crash (not JSON) is ignored."""
    raw = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    lines = []
    for k, line in enumerate(raw):
        try:
            lines.append(json.loads(line))
        except ValueError as exc:
            if k == len(raw) - 1:
                break
            raise CampaignSourceError(path, f"line {k + 1} is not JSON ({exc})") from exc
    return lines


def _campaign_entries(lines: list[dict], base: Path) -> list[Entry]:
    """Last non-rejected line per (batch, index) of a campaign_trials.jsonl."""
    last: dict[tuple[int, int], dict] = {}
    for line in lines:
        if line.get("status") != "rejected" and line.get("record"):
            last[(int(line["batch"]), int(line["index"]))] = line
    out = []
    for key in sorted(last):
        line = last[key]
        arch = base / line["archive"] if line.get("archive") else None
        out.append(Entry(str(line["trial_id"]), dict(line["record"]), arch if arch and arch.is_file() else None,
                          line))
    return out


def _record_entries(records: Sequence[Any], archives_dir: Path | None, source: Any) -> tuple[list[Entry], list]:
    entries, skipped = [], []
    for r in records:
        if not isinstance(r, Mapping):
            raise CampaignSourceError(source, f"a record is a {type(r).__name__}, not an object")
        if "record" in r and "batch" in r:  # a campaign line given directly
            if r.get("status") == "rejected" or not r.get("record"):
                continue
            camp, r = dict(r), dict(r["record"])
        else:
            camp = None
        tid = str(r.get("id") or r.get("trial_id") or "")
        if not tid:
            raise CampaignSourceError(source, "a record has no 'id'")
        if not r.get("result") or r.get("status") == "rejected":
            skipped.append({"trial_id": tid, "reason": f"status {r.get('status')}, no result"})
            continue
        arch = None
        if archives_dir is not None and (archives_dir / f"{tid}.mcap").is_file():
            arch = archives_dir / f"{tid}.mcap"
        elif r.get("archive_path") and Path(r["archive_path"]).is_file():
            arch = Path(r["archive_path"])
        entries.append(Entry(tid, dict(r), arch, camp))
    return entries, skipped


def collect_entries(source: Any, archives_dir: str | Path | None) -> tuple[list[Entry], list, str]:
    """(entries, skipped, description) of a campaign source (a list of :class:`Path`: those
    archive files, e.g. a fleet selection fetched from a bucket)."""
    adir = Path(archives_dir) if archives_dir is not None else None
    if isinstance(source, (list, tuple)) and source and all(isinstance(p, Path) for p in source):
        missing = [p for p in source if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"archive not found: {missing[0]}")
        return [Entry(p.stem, None, p) for p in source], [], f"{len(source)} archives"
    if isinstance(source, (list, tuple)):
        e, sk = _record_entries(source, adir, "records")
        return e, sk, f"{len(source)} trial records"
    src = Path(source)
    if src.is_dir():
        jl = src / CAMPAIGN_TRIALS_FILE
        if jl.is_file():
            return _campaign_entries(read_jsonl(jl), src), [], f"campaign {src}"
        files = sorted(src.glob("*.mcap")) or sorted((src / "archives").glob("*.mcap"))
        if not files:
            raise CampaignSourceError(src, f"no *.mcap files (nor {CAMPAIGN_TRIALS_FILE})")
        return [Entry(f.stem, None, f) for f in files], [], f"archives in {src}"
    if not src.is_file():
        raise FileNotFoundError(f"campaign source not found: {src}")
    if adir is None and (src.parent / "archives").is_dir():
        adir = src.parent / "archives"
    if src.suffix == ".mcap":
        return [Entry(src.stem, None, src)], [], f"archive {src}"
    if src.suffix == ".jsonl":
        lines = read_jsonl(src)
        if lines and "record" in lines[0]:
            return _campaign_entries(lines, src.parent), [], f"campaign {src}"
        e, sk = _record_entries(lines, adir, src)
        return e, sk, f"trial records {src}"
    try:
        doc = json.loads(src.read_text())
    except ValueError as exc:
        raise CampaignSourceError(src, f"not JSON ({exc})") from exc
    if isinstance(doc, Mapping) and isinstance(doc.get("trials"), list):
        doc = doc["trials"]
    if not isinstance(doc, list):
        raise CampaignSourceError(src, "expected a JSON list of trial records (GET /trials)")
    e, sk = _record_entries(doc, adir, src)
    return e, sk, f"trial records {src}"


def load_energy_reference(reference: Any, label: str | None = None) -> dict:
    """A reference episode-energy distribution for fig:energy_distribution.

    Accepts a list of episode energies [J], or a JSON file / object with
    ``episode_energy_j`` (list) or ``energy_percentiles_j`` (``{"p5": ..}``, e.g. a
    ``campaign.json``), optionally under ``runs[0]`` (``g1reach eval --compare`` output).
    Returns ``{"label", "n", "percentiles_j", "source"}``.

    Raises:
        FileNotFoundError: a path that does not exist.
        ReferenceDistributionError: no distribution found.
    """
    src = reference
    if isinstance(reference, (str, Path)):
        p = Path(reference)
        if not p.is_file():
            raise FileNotFoundError(f"reference file not found: {p}")
        try:
            reference = json.loads(p.read_text())
        except ValueError as exc:
            raise ReferenceDistributionError(p, [f"not JSON: {exc}"]) from exc
        label = label or p.stem
    if isinstance(reference, Mapping) and isinstance(reference.get("runs"), list) and reference["runs"]:
        reference = reference["runs"][0]
    energies = None
    if isinstance(reference, (list, tuple)):
        energies = reference
    elif isinstance(reference, Mapping):
        for key in ("episode_energy_j", "energies_j"):
            if isinstance(reference.get(key), list):
                energies = reference[key]
        if isinstance(reference.get("energy_j"), list):
            energies = reference["energy_j"]
        if energies is None and isinstance(reference.get("energy_percentiles_j"), Mapping):
            pct = {f"p{p}": as_float(reference["energy_percentiles_j"].get(f"p{p}")) for p in ENERGY_PERCENTILES}
            if any(v is not None for v in pct.values()):
                n = reference.get("n_trials", reference.get("episodes"))
                name = label or reference.get("label") or ("campaign" if "table" in reference else "reference")
                return {"label": name, "n": n, "percentiles_j": pct, "source": str(src)[:200]}
    if energies is None:
        raise ReferenceDistributionError(src, list(reference) if isinstance(reference, Mapping) else
                                         [type(reference).__name__])
    a = finite_values(energies)
    if a.size == 0:
        raise ReferenceDistributionError(src, ["an empty energy list"])
    name = label or (reference.get("controller") if isinstance(reference, Mapping) else None) or "reference"
    return {"label": str(name), "n": int(a.size), "source": str(src)[:200],
            "percentiles_j": {f"p{p}": float(np.percentile(a, p)) for p in ENERGY_PERCENTILES}}
