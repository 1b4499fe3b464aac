"""``manifest.json`` of a stage output: what was made, from what, and how far it got.

    {
      "stage": "generate", "labelkit_version": "0.1.0", "schema_version": "1.0",
      "config": {...}, "config_hash": "…", "lineage_hash": "…", "renderer": "egl",
      "inputs": {"scenes": "../generate"}, "num_shards": 4,
      "shards": {"0": {"file": "data/shard-00000.parquet", "rows": 12, "bytes": …,
                       "sha256": "…", "status": "done", "stats": {...}}}
    }

``config_hash`` hashes the stage's own config section; ``lineage_hash`` adds the lineage
of the stages it reads (``lineage_hash()``), so it names what the folder holds.
``inputs`` are relative to the stage folder when they lie in the same build folder
(``record_path``), so a copied or moved build folder reads its own data.

Several processes (a process pool, a Slurm array) commit shards into one manifest:
every update takes an exclusive ``flock`` on ``manifest.lock``, re-reads the file,
changes one entry and replaces the file atomically. A shard counts as committed when
its entry says ``done`` and its file exists with the recorded size; the runner also
checks its sha256 (``shard_problem``) before trusting it.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from labelkit import __version__
from labelkit.errors import DamagedShard, ManifestMismatch
from schemas.arrow import SCHEMA_VERSION, missing_since
from schemas.io import ShardInfo, cached_sha256

MANIFEST = "manifest.json"


def manifest_path(stage_dir: str | os.PathLike) -> Path:
    return Path(stage_dir) / MANIFEST


def read_manifest(stage_dir: str | os.PathLike) -> dict | None:
    p = manifest_path(stage_dir)
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise ManifestMismatch(
            f"{p}: not a labelkit manifest (binary data, not UTF-8 JSON); remove the folder "
            "to rebuild"
        ) from None
    except json.JSONDecodeError as e:
        raise ManifestMismatch(f"{p}: not valid JSON ({e}); remove the folder to rebuild") from None
    shards = data.get("shards") if isinstance(data, dict) else None
    if (
        not isinstance(data, dict)
        or not isinstance(data.get("stage"), str)
        or not isinstance(shards, dict)
        or not all(isinstance(s, dict) for s in shards.values())
    ):
        raise ManifestMismatch(
            f"{p}: not a labelkit manifest (expected an object with 'stage', 'num_shards' "
            "and 'shards'); remove the folder to rebuild"
        )
    return data


def _write_json_atomic(path: Path, data: dict) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


@contextmanager
def _locked(stage_dir: Path):
    stage_dir.mkdir(parents=True, exist_ok=True)
    with open(stage_dir / "manifest.lock", "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def update_manifest(stage_dir: str | os.PathLike, change: Callable[[dict], None]) -> dict:
    """Apply ``change`` to the manifest under the lock and write it back atomically."""
    d = Path(stage_dir)
    with _locked(d):
        data = read_manifest(d) or {}
        before = json.dumps(data, sort_keys=True)
        change(data)
        if json.dumps(data, sort_keys=True) != before or not manifest_path(d).is_file():
            _write_json_atomic(manifest_path(d), data)  # an unchanged manifest is not rewritten
    return data


def init_manifest(
    stage_dir: str | os.PathLike,
    stage: str,
    config: dict,
    config_hash: str,
    num_shards: int,
    inputs: dict[str, str] | None = None,
    extra: dict[str, Any] | None = None,
    lineage: str | None = None,
) -> dict:
    """Create the manifest, or check that the existing one is of the same stage and config.

    ``lineage`` (``lineage_hash``) identifies the stage's own config together with what
    its inputs hold; a folder of the same config over other inputs is another output.
    Raises ``ManifestMismatch`` (naming both hashes) when the folder was made by another
    config or from other inputs: nothing is written then.
    """

    def change(data: dict) -> None:
        if data:
            same_lineage = (
                lineage is None
                or data.get("lineage_hash") is None
                or data.get("lineage_hash") == lineage
            )
            if data.get("stage") != stage or data.get("config_hash") != config_hash:
                raise ManifestMismatch(
                    f"{manifest_path(stage_dir)}: this folder holds the '{data.get('stage')}' "
                    f"output of config {data.get('config_hash')}, not '{stage}' of config "
                    f"{config_hash}. Use another --out folder, or delete this one to rebuild."
                )
            made = str(data.get("schema_version", ""))
            if made.split(".")[0] != SCHEMA_VERSION.split(".")[0]:
                raise ManifestMismatch(
                    f"{manifest_path(stage_dir)}: this folder was written with schema {made}, "
                    f"this labelkit writes {SCHEMA_VERSION}; resuming would mix the two. "
                    "Delete the folder to rebuild (or upgrade a finished benchmark with "
                    "python -m schemas.upgrade OLD NEW)."
                )
            if not same_lineage:
                raise ManifestMismatch(
                    f"{manifest_path(stage_dir)}: this folder holds '{stage}' made from other "
                    f"inputs (lineage {data.get('lineage_hash')}, not {lineage}). Use another "
                    "--out folder, or delete this one to rebuild."
                )
            if extra:
                for key, value in extra.items():
                    data.setdefault(key, value)
            return
        data.update(
            stage=stage,
            labelkit_version=__version__,
            schema_version=SCHEMA_VERSION,
            config=config,
            config_hash=config_hash,
            lineage_hash=lineage or config_hash,
            inputs=inputs or {},
            num_shards=int(num_shards),
            shards={},
            **(extra or {}),
        )

    d = Path(stage_dir)
    existing = read_manifest(d)
    if existing is not None:
        # Check before taking the lock so a mismatch never creates files.
        change(dict(existing))
    return update_manifest(d, change)


def record_path(stage_dir: str | os.PathLike, target: str | os.PathLike) -> str:
    """How a manifest in ``stage_dir`` records the folder ``target`` it reads: relative to
    ``stage_dir`` (``../generate``) when both lie in the same build folder (the parent of
    ``stage_dir``), absolute otherwise. A copied or moved build folder then reads its own
    data."""
    base = Path(os.path.abspath(stage_dir))
    t = Path(os.path.abspath(target))
    if base.parent in (t, *t.parents):
        return os.path.relpath(t, base)
    return str(t)


def input_path(stage_dir: str | os.PathLike, recorded: str) -> Path:
    """The folder a manifest of ``stage_dir`` names (``record_path``'s inverse), absolute."""
    p = Path(recorded)
    if p.is_absolute():
        return p
    return Path(os.path.normpath(Path(os.path.abspath(stage_dir)) / p))


def manifest_input(stage_dir: str | os.PathLike, key: str) -> Path:
    """Input ``key`` of the manifest of ``stage_dir``, resolved; a clear error when absent."""
    data = read_manifest(stage_dir) or {}
    inputs = data.get("inputs")
    if not isinstance(inputs, dict) or key not in inputs:
        raise ManifestMismatch(
            f"{manifest_path(stage_dir)}: names no '{key}' input; is this a labelkit stage folder?"
        )
    return input_path(stage_dir, inputs[key])


def lineage_hash(config_hash: str, inputs: dict[str, str]) -> str:
    """The identity of a stage's output: its own config hash and its inputs' lineages.

    Recorded in every manifest as ``lineage_hash``. A root stage (no inputs) has
    ``lineage_hash == config_hash``; a change in one section changes the lineage of
    that stage and of every stage after it, and of nothing before it.
    """
    if not inputs:
        return config_hash
    import hashlib

    blob = json.dumps({"config": config_hash, "inputs": inputs}, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def commit_shard(
    stage_dir: str | os.PathLike, index: int, info: ShardInfo, stats: dict | None = None
) -> None:
    """Record a finished shard (its file is already in place)."""

    def change(data: dict) -> None:
        data.setdefault("shards", {})[str(index)] = {
            "file": info.file,
            "rows": info.rows,
            "bytes": info.bytes,
            "sha256": info.sha256,
            "status": "done",
            "stats": stats or {},
        }

    update_manifest(stage_dir, change)


def record_failure(stage_dir: str | os.PathLike, index: int, error: str) -> None:
    def change(data: dict) -> None:
        data.setdefault("shards", {})[str(index)] = {"status": "failed", "error": error}

    update_manifest(stage_dir, change)


def shard_done(stage_dir: str | os.PathLike, index: int, manifest: dict | None = None) -> bool:
    data = manifest if manifest is not None else read_manifest(stage_dir)
    if not data:
        return False
    entry = data.get("shards", {}).get(str(index))
    if not entry or entry.get("status") != "done":
        return False
    path = Path(stage_dir) / entry["file"]
    return path.is_file() and path.stat().st_size == entry["bytes"]


def done_shards(stage_dir: str | os.PathLike, verify: bool = False) -> set[int]:
    """Indices of committed shards; with ``verify``, only those whose sha256 still matches."""
    data = read_manifest(stage_dir)
    if not data:
        return set()
    done = {int(k) for k in data.get("shards", {}) if shard_done(stage_dir, int(k), data)}
    if verify:
        done = {i for i in done if shard_problem(stage_dir, i, data) is None}
    return done


def shard_problem(stage_dir: str | os.PathLike, index: int, data: dict | None = None) -> str | None:
    """Why committed shard ``index`` cannot be used (missing, size, sha256), or None."""
    data = data if data is not None else read_manifest(stage_dir) or {}
    entry = data.get("shards", {}).get(str(index))
    if not entry or entry.get("status") != "done":
        return "not committed"
    path = Path(stage_dir) / entry["file"]
    if not path.is_file():
        return f"{path}: missing"
    if path.stat().st_size != entry["bytes"]:
        return f"{path}: {path.stat().st_size} bytes, the manifest says {entry['bytes']}"
    if entry.get("sha256") and cached_sha256(path) != entry["sha256"]:
        return f"{path}: sha256 does not match the manifest (the file was changed or damaged)"
    return None


ORPHAN_AGE_S = 60.0
"""A temporary shard file (``.NAME.PID.tmp``) older than this whose process is gone from
this host is an orphan of a killed writer; younger ones may belong to a writer on
another node (a Slurm array), so they are left alone."""


def input_shards(stage_dir: str | os.PathLike, expected_stage: str) -> int:
    """Shard count of an input stage folder.

    Stages downstream of ``generate`` keep its shard indices (shard i reads shard i), so
    a shard can start as soon as its input shard is committed.
    """
    data = read_manifest(stage_dir)
    if data is None:
        raise FileNotFoundError(f"{stage_dir}: no manifest.json (is this a labelkit stage folder?)")
    if data.get("stage") != expected_stage:
        raise FileNotFoundError(
            f"{stage_dir}: holds the '{data.get('stage')}' stage, expected '{expected_stage}'"
        )
    return int(data["num_shards"])


def require_input(stage_dir: str | os.PathLike, index: int) -> Path:
    """The committed input shard ``index`` of ``stage_dir`` (its manifest's file), or a clear
    error."""
    data = read_manifest(stage_dir)
    entry = (data or {}).get("shards", {}).get(str(index)) or {}
    if entry.get("status") != "done":
        raise FileNotFoundError(f"{stage_dir}: shard {index} is not committed yet")
    problem = shard_problem(stage_dir, index, data)  # committed, then deleted or changed
    if problem is not None:
        stage = data.get("stage", "?")
        raise DamagedShard(
            f"{problem}; it is shard {index} of the '{stage}' stage: rerun the build (or "
            f"`labelkit {stage}`) to redo it"
        )
    return Path(stage_dir) / data["shards"][str(index)]["file"]


def clean_orphans(stage_dir: str | os.PathLike) -> int:
    """Remove orphaned temporary files under ``stage_dir``; returns how many."""
    import time

    removed = 0
    now = time.time()
    for tmp in Path(stage_dir).rglob(".*.tmp"):
        pid = tmp.name.rsplit(".", 2)[-2]
        alive = pid.isdigit() and _pid_alive(int(pid))
        if not alive and now - tmp.stat().st_mtime > ORPHAN_AGE_S:
            tmp.unlink(missing_ok=True)
            removed += 1
    return removed


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def format_manifest(data: dict, stage_dir: str | os.PathLike = "") -> str:
    """A readable summary of a manifest for ``labelkit info``."""
    shards = data.get("shards", {})
    done = [s for s in shards.values() if s.get("status") == "done"]
    failed = {k: s for k, s in shards.items() if s.get("status") == "failed"}
    rows = sum(s["rows"] for s in done)
    size = sum(s["bytes"] for s in done)
    lines = [
        f"{stage_dir}",
        f"  stage            {data.get('stage')}",
        f"  labelkit         {data.get('labelkit_version')}  (schema {data.get('schema_version')})",
        f"  config hash      {data.get('config_hash')}",
        f"  lineage hash     {data.get('lineage_hash')}",
    ]
    for lacking in missing_since(str(data.get("schema_version", ""))):
        lines.append(f"  lacks            {lacking}")
    if data.get("renderer"):
        lines.append(f"  renderer         {data['renderer']}")
    for name, path in (data.get("inputs") or {}).items():
        lines.append(f"  input {name:<10} {path}")
    lines += [
        f"  shards           {len(done)} done / {data.get('num_shards')} ({len(failed)} failed)",
        f"  rows             {rows}",
        f"  bytes            {size / 1e6:.1f} MB"
        + (f"  ({size / rows / 1e3:.0f} kB per row)" if rows else ""),
    ]
    for k, s in sorted(failed.items(), key=lambda kv: int(kv[0])):
        lines.append(f"  failed shard {k}: {s.get('error', '')[:200]}")
    return "\n".join(lines)
