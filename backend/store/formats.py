"""Demonstration file formats: DAPG pickle, NPZ and JSON, read and written. This is the one
reader of DAPG demo pickles (imports, uploads and `dexstudio train --demos-file` alike).
Minari datasets (folders, not files) are backend/store/minari_format.py's.

DAPG format: a pickled list of dicts with `observations`, `actions`, `rewards` and
`init_state_dict` (the mjrl/DAPG convention). Pickles are never loaded with `pickle.load`:
`backend.core.safe_pickle` resolves only plain containers and numpy array/dtype/scalar
reconstructors, and refuses everything else (a pickle that would run a command is rejected
before anything runs). NPZ and JSON are DexStudio's own lossless formats (all arrays + metadata).

All readers parse and validate the whole file before returning, so an import can be
all-or-nothing. This module must not import the database layer or FastAPI.
"""

from __future__ import annotations

import io
import json
import pickle
import zipfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from backend.core import safe_pickle
from backend.core.strict_json import strict_loads
from backend.core.trajectory import Trajectory, TrajectoryError

FORMATS = ("dapg", "npz", "json")
# Export also writes Minari datasets (backend/store/minari_format.py): a folder, or over REST
# that folder zipped. They are imported from a local folder only (`dexstudio demos import`),
# never uploaded: an HDF5 file from an upload would put libhdf5's parser before any token.
# LeRobot datasets (backend/store/lerobot_format.py) are export-only the same way.
EXPORT_FORMATS = (*FORMATS, "minari", "lerobot")
#: Export formats that are a folder (zipped over REST), not one file.
FOLDER_FORMATS = ("minari", "lerobot")
#: The most an NPZ upload may unpack to (its members' declared sizes, checked before any is
#: read): a compressed file of a few MB must not inflate to gigabytes (a zip bomb). 25 relocate
#: demos of 200 steps are about 4 MB unpacked.
MAX_NPZ_UNPACKED_BYTES = 2 * 1024**3
JSON_FORMAT_NAME = "dexstudio-demos"
JSON_FORMAT_VERSION = 1


class FormatError(ValueError):
    """A demonstration file that cannot be read (bad format, unsafe pickle, bad arrays)."""


class UnsafePickleError(FormatError, safe_pickle.UnsafePickleError):
    """The pickle references something outside the allow-list; nothing was executed."""


# ---------------------------------------------------------------------- safe unpickling
def safe_loads(data: bytes) -> Any:
    """Load a demo pickle through the restricted unpickler (numpy arrays and plain containers
    only); any failure is a FormatError."""
    try:
        obj = safe_pickle.restricted_loads(data, safe_pickle.NUMPY_GLOBALS)
    except safe_pickle.UnsafePickleError as exc:
        raise UnsafePickleError(f"{exc} (only numpy arrays and plain containers are "
                                "accepted in demonstration files)") from exc
    except Exception as exc:  # truncated/garbled pickles raise many different types
        raise FormatError(f"not a readable pickle: {type(exc).__name__}: {exc}") from exc
    _reject_object_arrays(obj)
    return obj


def _reject_object_arrays(obj: Any, depth: int = 0) -> None:
    if depth > 8:
        raise FormatError("pickle is nested too deeply")
    if isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise FormatError("object arrays are not accepted in demonstration files")
    elif isinstance(obj, dict):
        for value in obj.values():
            _reject_object_arrays(value, depth + 1)
    elif isinstance(obj, list | tuple):
        for value in obj:
            _reject_object_arrays(value, depth + 1)


# ---------------------------------------------------------------------- parsed file
@dataclass
class ParsedDemo:
    """One demonstration read from a file: its arrays and whatever metadata the file had."""

    trajectory: Trajectory
    meta: dict[str, Any] = field(default_factory=dict)


def _as_array(value: Any, where: str, *, ndim: int | None = None) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise FormatError(f"{where}: not a numeric array ({exc})") from exc
    if ndim is not None and array.ndim != ndim:
        raise FormatError(f"{where}: expected a {ndim}-d array, got shape {array.shape}")
    return array


def check_dims(traj: Trajectory, where: str, obs_dim: int | None, act_dim: int | None) -> None:
    """Refuse a trajectory whose observation or action size is not the task's, naming both."""
    if obs_dim is not None and traj.obs_dim != obs_dim:
        raise FormatError(f"{where}: observations have {traj.obs_dim} dims, the task has {obs_dim}")
    if act_dim is not None and traj.act_dim != act_dim:
        raise FormatError(f"{where}: actions have {traj.act_dim} dims, the task has {act_dim}")


def read_dapg(data: bytes, task: str, *, obs_dim: int | None = None,
              act_dim: int | None = None) -> list[ParsedDemo]:
    """Parse a DAPG demo pickle (list of dicts) with the restricted unpickler."""
    paths = safe_loads(data)
    if isinstance(paths, dict):  # a single path
        paths = [paths]
    if not isinstance(paths, list) or not paths:
        raise FormatError("a DAPG demo file must hold a non-empty list of dicts")
    out = []
    for i, path in enumerate(paths):
        where = f"demo {i}"
        if not isinstance(path, dict):
            raise FormatError(f"{where}: expected a dict, got {type(path).__name__}")
        missing = [k for k in ("observations", "actions", "rewards") if k not in path]
        if missing:
            raise FormatError(f"{where}: missing key(s) {', '.join(missing)}")
        init = path.get("init_state_dict") or {}
        if not isinstance(init, dict):
            raise FormatError(f"{where}: init_state_dict must be a dict")
        try:
            traj = Trajectory(
                task=task,
                observations=_as_array(path["observations"], f"{where} observations", ndim=2),
                actions=_as_array(path["actions"], f"{where} actions", ndim=2),
                rewards=_as_array(path["rewards"], f"{where} rewards"),
                init_state={str(k): _as_array(v, f"{where} init_state_dict[{k!r}]")
                            for k, v in init.items()},
            )
        except TrajectoryError as exc:
            raise FormatError(f"{where}: {exc}") from exc
        check_dims(traj, where, obs_dim, act_dim)
        out.append(ParsedDemo(traj))
    return out


def write_dapg(trajectories: list[Trajectory]) -> bytes:
    """DAPG pickle of trajectories (only the four standard keys, plain numpy arrays)."""
    paths = [{"observations": t.observations, "actions": t.actions, "rewards": t.rewards,
              "init_state_dict": dict(t.init_state)} for t in trajectories]
    return pickle.dumps(paths, protocol=4)


def write_npz(demos: list[tuple[Trajectory, dict[str, Any]]]) -> bytes:
    """NPZ with `meta` (JSON list of per-demo metadata) and `demo<i>/<array>` entries."""
    arrays: dict[str, np.ndarray] = {}
    metas = []
    for i, (traj, meta) in enumerate(demos):
        metas.append({**meta, "task": traj.task})
        for name, value in traj.arrays().items():
            arrays[f"demo{i}/{name}"] = value
    arrays["meta"] = np.array(json.dumps(metas))
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def check_unpacked_size(data: bytes, limit: int | None = None) -> None:
    """FormatError if the zip archive `data` declares more than `limit` unpacked bytes
    (default MAX_NPZ_UNPACKED_BYTES; zip readers stop at a member's declared size, so the
    declaration bounds what reading costs)."""
    limit = MAX_NPZ_UNPACKED_BYTES if limit is None else limit
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            declared = sum(info.file_size for info in archive.infolist())
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise FormatError(f"not a readable NPZ file: {type(exc).__name__}: {exc}") from exc
    if declared > limit:
        raise FormatError(f"NPZ file of {len(data)} bytes declares {declared} bytes unpacked, "
                          f"over the {limit}-byte limit")


def read_npz(data: bytes, task: str, *, obs_dim: int | None = None,
             act_dim: int | None = None) -> list[ParsedDemo]:
    """Parse DexStudio NPZ (also a plain NPZ of one demo with top-level array names)."""
    check_unpacked_size(data)
    try:
        archive = np.load(io.BytesIO(data), allow_pickle=False)
        entries = {name: archive[name] for name in archive.files}
    except Exception as exc:  # zip/npy errors come in many types
        raise FormatError(f"not a readable NPZ file: {type(exc).__name__}: {exc}") from exc
    metas: list[dict[str, Any]] = []
    if "meta" in entries:
        try:
            metas = json.loads(str(entries.pop("meta")))
        except json.JSONDecodeError as exc:
            raise FormatError(f"NPZ meta is not valid JSON: {exc}") from exc
    groups: dict[str, dict[str, np.ndarray]] = {}
    for name, value in entries.items():
        prefix, _, rest = name.partition("/")
        if rest and prefix.startswith("demo"):
            groups.setdefault(prefix, {})[rest] = value
        else:
            groups.setdefault("demo0", {})[name] = value
    out = []
    for key in sorted(groups, key=lambda k: int(k[4:]) if k[4:].isdigit() else 0):
        index = int(key[4:]) if key[4:].isdigit() else 0
        meta = metas[index] if index < len(metas) and isinstance(metas[index], dict) else {}
        _check_task(meta, task, key)
        try:
            traj = Trajectory.from_arrays(task, groups[key])
        except TrajectoryError as exc:
            raise FormatError(f"{key}: {exc}") from exc
        check_dims(traj, key, obs_dim, act_dim)
        out.append(ParsedDemo(traj, {k: v for k, v in meta.items() if k != "task"}))
    if not out:
        raise FormatError("NPZ file holds no demonstrations")
    return out


def write_json(demos: list[tuple[Trajectory, dict[str, Any]]]) -> bytes:
    """JSON document {"format", "version", "demos": [{"meta", "arrays"}]} (lists of floats)."""
    body = {"format": JSON_FORMAT_NAME, "version": JSON_FORMAT_VERSION, "demos": [
        {"meta": {**meta, "task": traj.task},
         "arrays": {name: value.tolist() for name, value in traj.arrays().items()}}
        for traj, meta in demos]}
    return json.dumps(body).encode()


def read_json(data: bytes, task: str, *, obs_dim: int | None = None,
              act_dim: int | None = None) -> list[ParsedDemo]:
    """Parse DexStudio JSON demos."""
    try:
        body = strict_loads(data)
    except (ValueError, UnicodeDecodeError) as exc:  # malformed, or a NaN / huge integer
        raise FormatError(f"not valid JSON: {exc}") from exc
    if not isinstance(body, dict) or body.get("format") != JSON_FORMAT_NAME:
        raise FormatError(f"JSON file is not a {JSON_FORMAT_NAME!r} document")
    demos = body.get("demos")
    if not isinstance(demos, list) or not demos:
        raise FormatError("JSON document has no 'demos' list")
    out = []
    for i, entry in enumerate(demos):
        where = f"demo {i}"
        if not isinstance(entry, dict) or not isinstance(entry.get("arrays"), dict):
            raise FormatError(f"{where}: expected an object with 'arrays'")
        meta = entry.get("meta") or {}
        if not isinstance(meta, dict):
            raise FormatError(f"{where}: 'meta' must be an object")
        _check_task(meta, task, where)
        arrays = {name: _as_array(value, f"{where} {name}")
                  for name, value in entry["arrays"].items()}
        try:
            traj = Trajectory.from_arrays(task, arrays)
        except TrajectoryError as exc:
            raise FormatError(f"{where}: {exc}") from exc
        check_dims(traj, where, obs_dim, act_dim)
        out.append(ParsedDemo(traj, {k: v for k, v in meta.items() if k != "task"}))
    return out


def _check_task(meta: dict[str, Any], task: str, where: str) -> None:
    recorded = meta.get("task")
    if recorded is not None and recorded != task:
        raise FormatError(f"{where}: recorded for task {recorded!r}, imported as {task!r}")


def detect_format(filename: str | None, data: bytes) -> str:
    """Format from the file name's extension, else from the content's first bytes."""
    name = (filename or "").lower()
    if name.endswith((".pickle", ".pkl")):
        return "dapg"
    if name.endswith(".npz"):
        return "npz"
    if name.endswith(".json"):
        return "json"
    if name.endswith(".zip"):
        raise FormatError(f"{filename}: a zip is not a demo file here; a Minari dataset (e.g. "
                          "from format=minari) imports from its unzipped folder with "
                          "`dexstudio demos import FOLDER`")
    if data[:2] == b"PK":
        return "npz"
    if data[:1] == b"\x80":
        return "dapg"
    if data.lstrip()[:1] == b"{":
        return "json"
    raise FormatError(
        f"cannot tell the format of {filename or 'the upload'}; use .pickle (DAPG), .npz or .json")


def read_demos(data: bytes, fmt: str, task: str, *, obs_dim: int | None = None,
               act_dim: int | None = None) -> list[ParsedDemo]:
    """Parse a demo file of format `fmt` (dapg | npz | json) for `task`."""
    readers = {"dapg": read_dapg, "npz": read_npz, "json": read_json}
    if fmt not in readers:
        raise FormatError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    return readers[fmt](data, task, obs_dim=obs_dim, act_dim=act_dim)


def write_demos(demos: list[tuple[Trajectory, dict[str, Any]]], fmt: str) -> bytes:
    """Serialise demos in format `fmt` (dapg | npz | json)."""
    if fmt == "dapg":
        return write_dapg([t for t, _ in demos])
    if fmt == "npz":
        return write_npz(demos)
    if fmt == "json":
        return write_json(demos)
    raise FormatError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")


MEDIA_TYPES = {"dapg": "application/octet-stream", "npz": "application/zip",
               "json": "application/json", "minari": "application/zip",
               "lerobot": "application/zip"}
EXTENSIONS = {"dapg": "pickle", "npz": "npz", "json": "json", "minari": "zip", "lerobot": "zip"}


def encode_arrays(traj: Trajectory) -> bytes:
    """Compressed NPZ blob of one trajectory's arrays (the store's on-disk form)."""
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **traj.arrays())
    return buffer.getvalue()


def decode_arrays(blob: bytes, task: str) -> Trajectory:
    """Inverse of encode_arrays (no pickle involved: allow_pickle=False)."""
    with np.load(io.BytesIO(blob), allow_pickle=False) as archive:
        return Trajectory.from_arrays(task, {name: archive[name] for name in archive.files})
