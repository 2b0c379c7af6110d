"""Turn the recordings of result stores into city buffers, in place: one data format (idempotent).

A recording made before recordings were buffers is a trajectory file (``.pt``) beside its
record. A file cannot become a buffer from its bytes alone (it lacks the next state and the
action of each episode's last decision), so each one is collected again from its record's
config with the TorchRL collector, and the file is replaced only when the new buffer's
states, phases, valid mask, city, controller, seeds and features equal the file's bit for
bit (``mdrc_rl.collectors.recordings.convert_recording``). The record keeps its key, config
and result; its ``artefact_sha256`` becomes the folder's. A recording that does not
reproduce keeps its file (every reader still reads it) and is listed; a recording that is a
buffer already is left alone, so a second run changes nothing.

Recordings are found by kind: every record under ``<store>/trajectories/`` whose config is a
recording's, whatever its file is called (a rekeyed or relabelled store works the same).

Usage:
    python scripts/recordings_to_buffers.py                              # docs/results/store and docs/results/models
    python scripts/recordings_to_buffers.py --stores runs/store --quiet
"""

from __future__ import annotations

import argparse
import sys
import time

import torch

from mdrc_rl.collectors.recordings import convert_recording, recording_configs
from mdrc_rl.runs.store import ResultStore

STORES = ("docs/results/store", "docs/results/models")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--stores", nargs="+", default=list(STORES), help="result store roots")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    kept = 0
    for root in args.stores:
        store = ResultStore(root)
        for config in recording_configs(store):
            start = time.perf_counter()
            try:
                path, what = convert_recording(store, config, progress=not args.quiet)
            except ValueError as err:
                path, what = None, f"kept: {err}"
            kept += what.startswith("kept")
            print(f"{what:>9}  {time.perf_counter() - start:6.1f} s  {path}", flush=True)
    return 1 if kept else 0


if __name__ == "__main__":
    sys.exit(main())
