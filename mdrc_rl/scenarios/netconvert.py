"""Finding and running SUMO's tools (``netconvert``, ``netgenerate``; from the ``eclipse-sumo`` package).

Examples:
    >>> netconvert_binary().name
    'netconvert'
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

#: Options every plain-XML build uses. Coordinates are kept as given (CityFlow nets have
#: negative ones); no turnarounds or other connections are invented, since every allowed
#: movement is listed explicitly.
BASE_OPTIONS = (
    "--offset.disable-normalization",
    "true",
    "--no-turnarounds",
    "true",
    "--tls.guess",
    "false",
)


def netconvert_binary() -> Path:
    """The ``netconvert`` executable (see :func:`sumo_tool`)."""
    return sumo_tool("netconvert")


def sumo_tool(name: str) -> Path:
    """A SUMO executable (``netconvert``, ``netgenerate``, ``duarouter``): ``$SUMO_HOME/bin``, the ``sumo`` package, or PATH.

    Raises:
        ValueError: If none is found.
    """
    candidates = []
    if os.environ.get("SUMO_HOME"):
        candidates.append(Path(os.environ["SUMO_HOME"]) / "bin" / name)
    try:
        import sumo  # the eclipse-sumo wheel; it only exposes SUMO_HOME

        candidates.append(Path(sumo.SUMO_HOME) / "bin" / name)
    except ImportError:
        pass
    for path in candidates:
        if path.is_file() and os.access(path, os.X_OK):
            return path
    found = shutil.which(name)
    if found:
        return Path(found)
    raise ValueError(
        f"{name} not found (looked in {[str(p) for p in candidates]} and PATH); "
        "install eclipse-sumo==1.28.0"
    )


def run_netconvert(args: list[str], output: Path, cwd: Path | None = None) -> str:
    """Run ``netconvert`` with :data:`BASE_OPTIONS` plus ``args``, writing ``output``.

    Args:
        args: Input options, e.g. ``["--node-files", "a.nod.xml", ...]``.
        output: The ``.net.xml`` to write.
        cwd: Working folder for the process.

    Returns:
        netconvert's stderr (its warnings), for callers that want to log them.

    Raises:
        ValueError: If netconvert fails; the message holds its stderr.
    """
    cmd = [str(netconvert_binary()), *BASE_OPTIONS, *args, "--output-file", str(output)]
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, check=False)
    if proc.returncode != 0 or not Path(output).is_file():
        raise ValueError(
            f"netconvert failed with exit code {proc.returncode} for {output.name}:\n"
            f"{proc.stderr.strip() or proc.stdout.strip()}"
        )
    return proc.stderr
