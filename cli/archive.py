"""``g1reach archive recover``: per-trial MCAP archives."""

from __future__ import annotations

import argparse


def _cmd_archive_recover(args: argparse.Namespace) -> int:
    from telemetry.recovery import recover_archive

    r = recover_archive(args.file, args.out)
    state = "complete" if r.complete else f"truncated ({r.stop_reason})"
    last = f", last message at t = {r.last_t_s:.2f} s" if r.last_t_s is not None else ""
    print(f"{r.source}: {state}; wrote {r.output}: {r.messages} messages on {r.channels} channels, "
          f"{r.attachments} attachments, {r.metadata} metadata records{last}")
    return 0


def add_archive(sub) -> None:
    """``archive recover``."""
    ar = sub.add_parser("archive", help="per-trial MCAP archives")
    asub = ar.add_subparsers(dest="archive_command", required=True)
    arr = asub.add_parser("recover", help="rewrite a truncated MCAP archive (e.g. after a crash) into a valid one")
    arr.add_argument("file")
    arr.add_argument("--out", default=None, help="output MCAP; default FILE's stem + .recovered.mcap")
    arr.set_defaults(func=_cmd_archive_recover)


def _cmd_sync(args: argparse.Namespace) -> int:
    """Upload a folder's closed archives once; 0: every closed archive verified, 1: some left
    (offline, failed verification, not closed), 2: nothing could go (credentials, bucket)."""
    import sys
    from pathlib import Path

    from telemetry.errors import SyncCredentialsError, SyncStoreError
    from telemetry.sync import ArchiveSync, SyncConfig

    folder = Path(args.folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"archive folder not found: {folder}")
    config = SyncConfig(bucket_url=args.bucket, robot_id=args.robot_id, archive_dir=folder,
                        state_path=Path(args.state) if args.state else None, endpoint_url=args.endpoint_url,
                        region=args.region, profile=args.profile, delete_after_verify=args.delete_after_verify,
                        reverify=args.reverify, pass_max_files=None)  # the whole folder in one pass
    sync = ArchiveSync(config)  # BucketError (a ValueError) on a bad URL or robot id: main says so

    def progress(i: int, n: int, path: Path, outcome: str) -> None:
        size = path.stat().st_size if path.exists() else 0
        print(f"[{i + 1}/{n}] {path.name} {size / 1e3:.1f} kB: {outcome}", flush=True)

    try:
        r = sync.sync_once(progress=progress)
    except SyncCredentialsError as exc:
        print(f"g1reach sync: {exc}", file=sys.stderr)
        return 2
    except SyncStoreError as exc:
        print(f"g1reach sync: the store refused: {exc}", file=sys.stderr)
        return 2
    print(f"{len(r.uploaded)} uploaded ({r.uploaded_bytes / 1e6:.2f} MB), {len(r.present)} already in "
          f"{config.bucket_url}, {len(r.deleted)} deleted after verification, {len(r.not_closed)} not closed, "
          f"{len(r.failed)} failed, {r.duration_s:.1f} s")
    for name, why in r.failed.items():
        print(f"g1reach sync: {name}: {why}", file=sys.stderr)
    if r.not_closed:
        print(f"g1reach sync: not closed (being written, or cut: g1reach archive recover FILE): "
              f"{', '.join(r.not_closed)}", file=sys.stderr)
    if r.offline is not None:
        print(f"g1reach sync: {r.offline}; {r.left} archive(s) left, kept locally: run again to catch up",
              file=sys.stderr)
    return 1 if (r.offline is not None or r.failed or r.not_closed) else 0


def add_sync(sub) -> None:
    """``sync``: a folder's closed archives to the fleet bucket, once."""
    sp = sub.add_parser("sync", help="upload a folder's closed MCAP archives to the fleet bucket (S3-compatible), "
                                     "verify them, write their index (docs/fleet.md)")
    sp.add_argument("folder", nargs="?", default="runs/archives", help="archive folder (default runs/archives)")
    sp.add_argument("--bucket", required=True, help="s3://bucket[/prefix]")
    sp.add_argument("--robot-id", required=True, help="this robot's id (keys robots/<robot-id>/...)")
    sp.add_argument("--endpoint-url", default=None, help="a non-AWS store (MinIO, Ceph, ...); default: boto3's "
                                                         "(AWS_ENDPOINT_URL, the profile's)")
    sp.add_argument("--profile", default=None, help="boto3 profile; credentials only through boto3's chain")
    sp.add_argument("--region", default=None)
    sp.add_argument("--state", default=None, help="local state file (default FOLDER/.g1reach-sync.json)")
    sp.add_argument("--delete-after-verify", action="store_true",
                    help="delete each local archive once its upload is verified (size and sha256 by HEAD)")
    sp.add_argument("--reverify", action="store_true", help="check the already verified archives in the bucket "
                                                            "again (a corrupted object is uploaded again)")
    sp.set_defaults(func=_cmd_sync)
