"""Messages of a recording read by readers this project did not write, N of N.

For each file: the messages its statistics count (N), those rosbags' ``AnyReader`` reads and
decodes with its typestore (on the bag folder :func:`~tdarc_hil.telemetry.recording.rosbag2_folder`
makes), and those Foxglove's ``@mcap/core`` ``McapIndexedReader`` reads (``tests/js``, Node),
all and in a window from 10 s to 20 s of the run against ``mcap``'s reader's count for it.

Usage: ``python benchmarks/interop_counts.py RUN.mcap [RUN.mcap ...]`` (``tests/js`` set up:
``scripts/setup.sh --js``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
from pathlib import Path

from mcap.reader import make_reader
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from tdarc_hil.telemetry.recording import rosbag2_folder

JS = Path(__file__).resolve().parent.parent / "tests" / "js"


def _counts(path: Path) -> tuple[int, int, int]:
    """(messages the statistics count, the first log time, mcap's count in the window)."""
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n = summary.statistics.message_count
        t0 = summary.statistics.message_start_time
        window = sum(1 for _ in reader.iter_messages(starting_at=t0 + 10**10,
                                                     ending_at=t0 + 2 * 10**10))
    return n, t0, window


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", type=Path, nargs="+", metavar="RUN.mcap")
    args = ap.parse_args()
    node = shutil.which("node")
    for path in args.files:
        n, t0, window = _counts(path)
        with tempfile.TemporaryDirectory() as tmp:
            bag = rosbag2_folder(path, Path(tmp) / "bag")
            with AnyReader([bag], default_typestore=get_typestore(Stores.LATEST)) as reader:
                decoded = sum(1 for conn, _, raw in reader.messages()
                              if reader.deserialize(raw, conn.msgtype) is not None)
        line = f"{path}: rosbags AnyReader {decoded}/{n} decoded"
        if node is not None:
            done = subprocess.run([node, str(JS / "read_mcap.mjs"), str(path), str(t0 + 10**10),
                                   str(t0 + 2 * 10**10)], cwd=JS, capture_output=True,
                                  text=True, check=True)
            got = json.loads(done.stdout)
            line += (f"; @mcap/core McapIndexedReader {sum(got['messages'].values())}/{n},"
                     f" 10-20 s window {sum(got['window'].values())}/{window}")
        print(line)


if __name__ == "__main__":
    main()
