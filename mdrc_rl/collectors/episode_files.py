"""Reading one buffer episode's folder safely: every file checked before anything is mapped, read-only.

An episode folder is what :meth:`tensordict.TensorDict.memmap_` writes (``meta.json`` and one
``<key>.memmap`` per entry, ``next/`` likewise) plus ``episode.json``. Buffers are exchanged
between machines and cities, so a folder is read as untrusted input:

- nothing is unpickled: ``meta.json`` is parsed as JSON and must list exactly the buffer's
  keys (:func:`row_layout`), each a plain tensor of the expected dtype and shape (T, N, ...),
  (T, N) being what ``episode.json`` declares; an entry of any other kind (a pickled
  non-tensor leaf, an extra key) is refused;
- each ``.memmap`` file must be a regular file (no link) of exactly ``numel x itemsize``
  bytes, checked before it is mapped, so a truncated file or a shape claiming 384 GB is
  refused with the file named;
- a file is mapped privately (``torch.from_file(shared=False)``): reading never changes
  it, and writing to the returned tensors changes memory only.

Every refusal is a :class:`ValueError` naming the file and what was expected.

Examples:
    >>> import tempfile, pathlib
    >>> from mdrc_rl.collectors.buffers import dummy_episode
    >>> folder = pathlib.Path(tempfile.mkdtemp()) / "ep"
    >>> _ = dummy_episode(3, 2, 2).memmap_(prefix=folder)
    >>> read_episode_folder(folder, decisions=3, intersections=2, n_features=2)["state"].shape
    torch.Size([3, 2, 12, 2])
    >>> _ = (folder / "action.memmap").write_bytes(b"")
    >>> read_episode_folder(folder, decisions=3, intersections=2, n_features=2)
    Traceback (most recent call last):
    ...
    ValueError: .../ep/action.memmap holds 0 bytes; expected 48 (int64, shape (3, 2)): truncated or not this episode's file
"""

from __future__ import annotations

import json
import math
import stat
from collections.abc import Mapping
from pathlib import Path

import torch
from tensordict import TensorDict

from mdrc_rl import keys
from mdrc_rl.layout import MAX_PHASES, N_CHANNELS

META_FILE = "meta.json"
#: Largest JSON file of an episode read (episode.json, meta.json): ours are a few KB.
MAX_JSON_BYTES = 1 << 20
#: Keys of a ``meta.json`` that describe the TensorDict itself, not an entry.
_META_KEYS = {"shape", "device", "_type", "_format_version", "_class"}


def row_layout(n_features: int) -> dict[str | tuple[str, ...], tuple[torch.dtype, tuple[int, ...]]]:
    """Every key of a buffer episode -> its dtype and the shape of one row (after (T, N)).

    Examples:
        >>> row_layout(2)["state"]
        (torch.float32, (12, 2))
    """
    return {
        keys.BUFFER_STATE: (torch.float32, (N_CHANNELS, n_features)),
        keys.BUFFER_NEXT_STATE: (torch.float32, (N_CHANNELS, n_features)),
        keys.BUFFER_PHASE: (torch.float32, (MAX_PHASES,)),
        keys.BUFFER_ACTION: (torch.int64, ()),
        keys.BUFFER_EXPLORED: (torch.bool, ()),
        keys.BUFFER_VALID: (torch.bool, (N_CHANNELS,)),
        keys.BUFFER_INTERSECTION: (torch.int64, ()),
        keys.BUFFER_EPISODE: (torch.int64, ()),
        keys.BUFFER_DECISION: (torch.int64, ()),
        keys.BUFFER_NEXT_DONE: (torch.bool, (1,)),
    }


def read_json_file(path: Path, what: str) -> dict:
    """A small JSON object file of a buffer (regular file, at most :data:`MAX_JSON_BYTES`).

    Raises:
        ValueError: missing, a link, too large, not JSON, or not an object.
    """
    size = _plain_size(path, what)
    if size > MAX_JSON_BYTES:
        raise ValueError(f"{path} holds {size} bytes; a buffer's {what} is at most {MAX_JSON_BYTES} bytes")
    try:
        data = json.loads(path.read_bytes())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path} is not readable JSON ({what}): {err}") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path} holds a JSON {type(data).__name__}; expected an object ({what})")
    return data


def check_episode_folder(folder: Path, decisions: int, intersections: int, n_features: int) -> dict:
    """Check an episode folder's ``meta.json`` files and file sizes without mapping anything.

    Args:
        folder: The episode's folder.
        decisions: T, as its ``episode.json`` declares.
        intersections: N, as its ``episode.json`` declares.
        n_features: F, the buffer's feature count.

    Returns:
        Each key -> (its ``.memmap`` file, dtype, full shape (T, N, ...)).

    Raises:
        ValueError: a bad (T, N), a ``meta.json`` listing anything but the expected plain
            tensors, or a file missing, linked, or of a size other than its shape's.
    """
    for name, value in (("decisions", decisions), ("intersections", intersections)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{folder}: episode.json declares {name}={value!r}; expected a positive integer")
    batch = (decisions, intersections)
    layout = row_layout(n_features)
    groups: dict[tuple[str, ...], dict[str, tuple[torch.dtype, tuple[int, ...]]]] = {}
    for key, spec in layout.items():
        path = key if isinstance(key, tuple) else (key,)
        groups.setdefault(path[:-1], {})[path[-1]] = spec
    out = {}
    for prefix, leaves in groups.items():
        sub = folder.joinpath(*prefix)
        _plain_size(sub, "folder", folder=True)
        meta_path = sub / META_FILE
        meta = read_json_file(meta_path, "episode layout")
        children = {p[len(prefix)] for p in groups if len(p) > len(prefix) and p[: len(prefix)] == prefix}
        expected = set(leaves) | children
        unexpected = sorted(set(meta) - expected - _META_KEYS)
        missing = sorted(expected - set(meta))
        if unexpected or missing:
            raise ValueError(f"{meta_path} lists entries {unexpected} beyond the buffer's and lacks {missing}; "
                             f"expected exactly the plain tensors {sorted(expected)} (a buffer holds nothing else)")  # fmt: skip
        if meta.get("shape") != list(batch):
            raise ValueError(f"{meta_path} declares batch {meta.get('shape')!r}; expected {list(batch)} (episode.json's T, N)")
        for child in children:
            if meta[child] != {"type": "TensorDict"}:
                raise ValueError(f"{meta_path}: entry {child!r} is {meta[child]!r}; expected a nested plain TensorDict")
        for leaf, (dtype, row) in leaves.items():
            shape = (*batch, *row)
            entry = meta[leaf]
            want = {"dtype": str(dtype), "shape": list(shape)}
            if not isinstance(entry, Mapping) or entry.get("is_nested", False) is not False or entry.get("device", "cpu") != "cpu" \
                    or any(entry.get(k) != v for k, v in want.items()) or set(entry) - {"device", "dtype", "shape", "is_nested"}:  # fmt: skip
                raise ValueError(f"{meta_path}: entry {leaf!r} is {entry!r}; expected a plain tensor {want}")
            file = sub / f"{leaf}.memmap"
            size, needed = _plain_size(file, "memmap"), math.prod(shape) * dtype.itemsize
            if size != needed:
                raise ValueError(f"{file} holds {size} bytes; expected {needed} ({str(dtype).removeprefix('torch.')}, "
                                 f"shape {shape}): truncated or not this episode's file")  # fmt: skip
            out[(*prefix, leaf) if prefix else leaf] = (file, dtype, shape)
    return out


def read_episode_folder(folder: Path, decisions: int, intersections: int, n_features: int) -> TensorDict:
    """An episode's rows, batch (T, N), each file checked (:func:`check_episode_folder`) and mapped read-only.

    Raises:
        ValueError: what :func:`check_episode_folder` refuses, or states that are not finite.
    """
    files = check_episode_folder(folder, decisions, intersections, n_features)
    data = {}
    for key, (file, dtype, shape) in files.items():
        # shared=False: a private mapping; the file is opened read-only and never resized.
        data[key] = torch.from_file(str(file), shared=False, size=math.prod(shape), dtype=dtype).view(shape)
    for key in (keys.BUFFER_STATE, keys.BUFFER_NEXT_STATE):
        if not torch.isfinite(data[key]).all():
            raise ValueError(f"{files[key][0]} holds NaN or infinite states; a buffer's states are finite")
    return TensorDict(data, batch_size=(decisions, intersections))


def _plain_size(path: Path, what: str, folder: bool = False) -> int:
    """The size of a regular file (or a folder), neither a link nor a device; ValueError otherwise."""
    try:
        info = path.lstat()
    except OSError as err:
        raise ValueError(f"{path} is missing ({what} of a buffer episode): the episode is incomplete") from err
    if not (stat.S_ISDIR if folder else stat.S_ISREG)(info.st_mode):
        raise ValueError(f"{path} is not a {'plain folder' if folder else 'regular file'} ({what} of a buffer episode); "
                         "links and devices are refused")  # fmt: skip
    return info.st_size
