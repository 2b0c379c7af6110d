"""Checks shared by the checkpoint loaders: a readable file, bounded sizes, fitting weights.

A checkpoint is untrusted input. ``torch.load(..., weights_only=True)`` runs no code, but
the settings a file carries decide how large a module gets built, and its tensors are
copied into that module. These helpers turn each way a file can be wrong into a
``ValueError`` that names the file, the field or parameter at fault, the bad value and
what was expected, before anything large is allocated.

Examples:
    >>> check_size(64, "hidden_dim", 1, 4096, "m.pt: denoiser")
    64
    >>> check_size(999_999_999, "hidden_dim", 1, 4096, "m.pt: denoiser")
    Traceback (most recent call last):
    ...
    ValueError: m.pt: denoiser hidden_dim=999999999 is out of range: expected an int in [1, 4096]
"""

from __future__ import annotations

import numbers
import re
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path

import torch
from torch import nn

from mdrc_rl.io import load_plain

#: The first bytes of what ``torch.save`` writes: a zip archive (the default since torch
#: 1.6) or, for ``_use_new_zipfile_serialization=False``, a pickle (protocol 2).
_ZIP_MAGIC = b"PK\x03\x04"
_PICKLE_MAGIC = b"\x80"


def read_checkpoint_file(path: str | Path, fmt: str, what: str, written_by: str) -> dict:
    """Load one of our checkpoint files, saying plainly what is wrong with a bad one.

    Args:
        path: The file.
        fmt: The ``"format"`` tag it must carry.
        what: The kind of file, for messages (``"recovery checkpoint"``).
        written_by: The command that writes such files (``"mdrc train-recovery"``).

    Returns:
        The file's plain-data dict (loaded with ``weights_only=True``).

    Raises:
        ValueError: the file is missing, empty, truncated, not a torch checkpoint, pickles
            Python objects other than plain data, or is not a ``fmt`` file. The message
            names the file and what was expected.
    """
    path = Path(path)
    expected = f"expected an mdrc_rl {what} written by `{written_by}`"
    if path.is_file() and path.stat().st_size == 0:
        raise ValueError(f"{path} is empty (0 bytes), so it is not a loadable {what}; {expected}")
    try:
        return load_plain(path, fmt, what)
    except ValueError as err:
        cause = err.__cause__
        if cause is None:  # missing file or another format: load_plain's message says which
            raise ValueError(f"{err}; {expected}") from None
        raise ValueError(f"{path} {_why_unloadable(path, cause)}, so it is not a loadable {what}; {expected}") from cause


def _why_unloadable(path: Path, cause: BaseException) -> str:
    """What is wrong with a file ``torch.load`` refused, judged from its first bytes."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(len(_ZIP_MAGIC))
    text = str(cause)
    unsafe = re.search(r"Unsupported global: GLOBAL (\S+)", text)
    if unsafe:
        return (
            f"pickles the Python object {unsafe.group(1)}, which weights_only=True refuses to "
            f"load (a checkpoint holds only tensors and plain data)"
        )
    if head == _ZIP_MAGIC:
        if not zipfile.is_zipfile(path):
            return f"is truncated or damaged ({size} bytes: a torch zip archive that ends before its directory)"
        return f"is a zip archive that torch cannot read as a checkpoint ({_first_line(cause)})"
    if head.startswith(_PICKLE_MAGIC):
        if isinstance(cause, EOFError) or "truncated" in text or "EOF" in text:
            return f"is truncated ({size} bytes: a pickle-format torch file that ends early)"
        return f"is a pickle-format torch file that cannot be read ({_first_line(cause)})"
    return (
        f"is not a torch checkpoint (it begins with {head!r}; files written by torch.save begin "
        f"with {_ZIP_MAGIC!r})"
    )


def _first_line(err: BaseException) -> str:
    lines = str(err).strip().splitlines()
    return f"{type(err).__name__}: {lines[0] if lines else ''}".rstrip(": ")


def check_size(value: object, field: str, low: int, high: int, source: str) -> int:
    """Check that a size field holds an integer in ``[low, high]`` (bool and float refused).

    Args:
        value: The field's value as read.
        field: Its name, for the message.
        low: Smallest allowed value.
        high: Largest allowed value.
        source: Where it was read (file and section), for the message.

    Returns:
        ``value`` as an int.

    Raises:
        ValueError: not an integer, or out of range.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(
            f"{source} {field}={value!r} is a {type(value).__name__}: expected an int in [{low}, {high}]"
        )
    if not low <= value <= high:
        raise ValueError(f"{source} {field}={value} is out of range: expected an int in [{low}, {high}]")
    return int(value)


def check_keys(data: Mapping, required: Iterable[str], source: str, optional: Iterable[str] = ()) -> None:
    """Refuse a mapping with missing or unknown keys, listing them.

    Raises:
        ValueError: ``data`` is not a mapping, lacks one of ``required``, or has a key
            that is neither required nor optional.
    """
    if not isinstance(data, Mapping):
        raise ValueError(f"{source} is a {type(data).__name__}: expected a dict")
    required = list(required)
    allowed = set(required) | set(optional)
    missing = [k for k in required if k not in data]
    unknown = sorted(str(k) for k in data if k not in allowed)
    if missing or unknown:
        raise ValueError(
            f"{source} has missing keys {missing} and unknown keys {unknown}; expected the keys "
            f"{sorted(allowed)}"
        )


def load_weights(module: nn.Module, state_dict: object, source: str, allow_inf: Iterable[str] = ()) -> None:
    """Copy a checkpoint's ``state_dict`` into ``module`` after checking it fits.

    Every entry must be a tensor of the module's shape, with no NaN and, except for the
    entries in ``allow_inf`` (a bound that may be infinite), no infinite value.

    Args:
        module: The freshly built module.
        state_dict: The checkpoint's weights.
        source: Where they were read (the file), for messages.
        allow_inf: Entries allowed to hold +-inf.

    Raises:
        ValueError: not a dict, missing or unknown entries (all listed), a non-tensor
            entry, a shape that differs from the module's (name, shape and expected shape
            given), or non-finite values (name given).
    """
    if not isinstance(state_dict, Mapping):
        raise ValueError(f"{source}: state_dict is a {type(state_dict).__name__}: expected a dict of tensors")
    expected = module.state_dict()
    missing = [k for k in expected if k not in state_dict]
    unknown = sorted(str(k) for k in state_dict if k not in expected)
    if missing or unknown:
        raise ValueError(
            f"{source}: state_dict does not fit the {type(module).__name__} its settings describe: "
            f"missing keys {missing}, unknown keys {unknown}"
        )
    allow_inf = set(allow_inf)
    for name, want in expected.items():
        got = state_dict[name]
        if not isinstance(got, torch.Tensor):
            raise ValueError(f"{source}: parameter {name!r} is a {type(got).__name__}: expected a tensor")
        if got.shape != want.shape:
            raise ValueError(
                f"{source}: parameter {name!r} has shape {tuple(got.shape)}; the "
                f"{type(module).__name__} its settings describe expects {tuple(want.shape)}"
            )
        if got.is_floating_point() or got.is_complex():
            bad = got.isnan() if name in allow_inf else ~got.isfinite()
            if bool(bad.any()):
                kind = "NaN" if name in allow_inf else "NaN or infinite"
                raise ValueError(
                    f"{source}: parameter {name!r} holds {int(bad.sum())} {kind} values; "
                    f"refusing weights that are not finite"
                )
    module.load_state_dict(dict(state_dict))
