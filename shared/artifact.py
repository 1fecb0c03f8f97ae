"""Versioned model artifacts: one file format for every shipped model.

Layout: a magic line, one JSON header line (kind, format version, metadata, payload sha256), then
the pickled payload. Loading checks every part and raises `ModelLoadError` with a message that says
what is wrong and what to do, so a service refuses to start on a missing, corrupt or incompatible
model instead of running on garbage.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import pickle
import time
from pathlib import Path
from typing import Any

from shared.errors import ExoError

MAGIC = b"EXO-HLC-ARTIFACT\n"


class ModelLoadError(ExoError, RuntimeError):
    pass


def save_artifact(path: str | os.PathLike[str], kind: str, version: int, payload: Any, meta: dict[str, Any]) -> Path:
    """Write atomically (temp file + rename): a crash never leaves a half-written model in place."""
    path = Path(path)
    body = pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL)
    header = {
        "kind": kind,
        "version": version,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "sha256": hashlib.sha256(body).hexdigest(),
        "meta": meta,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as f:
        f.write(MAGIC + json.dumps(header, default=str).encode() + b"\n" + body)
    os.replace(tmp, path)
    return path


def read_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    path = Path(path)
    try:
        with open(path, "rb") as f:
            magic = f.readline()
            line = f.readline()
    except FileNotFoundError as exc:
        raise ModelLoadError(f"{path}: model file missing — train it with `exo train` or restore models/") from exc
    except OSError as exc:  # a folder, no permission, a models.dir that is a file
        raise ModelLoadError(f"{path}: model file unreadable ({(exc.strerror or str(exc)).lower()})") from exc
    if magic != MAGIC:
        raise ModelLoadError(f"{path}: not an exo-hlc model artifact (bad magic)")
    try:
        return json.loads(line)
    except json.JSONDecodeError as exc:
        raise ModelLoadError(f"{path}: corrupt artifact header") from exc


def load_artifact(path: str | os.PathLike[str], kind: str, version: int) -> tuple[Any, dict[str, Any]]:
    """(payload, header) of an artifact of `kind` at format `version`."""
    path = Path(path)
    header = read_header(path)
    if header.get("kind") != kind:
        raise ModelLoadError(f"{path}: holds a {header.get('kind')!r} model, expected {kind!r}")
    if header.get("version") != version:
        raise ModelLoadError(
            f"{path}: {kind} model format version {header.get('version')}, this software reads {version}"
            f" — retrain with `exo train {kind}`"
        )
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ModelLoadError(f"{path}: model file unreadable ({(exc.strerror or str(exc)).lower()})") from exc
    body = raw[len(MAGIC) + raw[len(MAGIC):].index(b"\n") + 1:]
    if hashlib.sha256(body).hexdigest() != header.get("sha256"):
        raise ModelLoadError(f"{path}: checksum mismatch, the file is corrupt or truncated")
    try:
        payload = pickle.load(io.BytesIO(body))
    except Exception as exc:  # a checksum-valid file that still fails to unpickle: incompatible code
        raise ModelLoadError(f"{path}: cannot load the {kind} model: {exc}") from exc
    return payload, header
