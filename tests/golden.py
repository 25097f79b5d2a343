"""Digest of what ``stabcli stabilize`` writes for the bundled sample.

The params CSV, the summary JSON (less timings and absolute paths) and the decoded
frames of the stabilized video are hashed; ``tests/test_golden.py`` compares them with
``tests/data/sample_golden.json``. A change that is meant to alter the output updates the
stored digest deliberately::

    python -m tests.golden --update

and says why in its commit message.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import av

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "sample_videos"
STORED = Path(__file__).resolve().parent / "data" / "sample_golden.json"
#: Left out: run-dependent (timings, paths, versions) or digested as files already (output_bytes).
VOLATILE_KEYS = ("timings", "outputs", "input", "versions", "output_bytes")


def _strip(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in VOLATILE_KEYS}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def frames_digest(video: Path) -> tuple[str, int]:
    """SHA-256 of every decoded frame's yuv420p planes, and the frame count."""
    h = hashlib.sha256()
    n = 0
    with av.open(str(video)) as container:
        for frame in container.decode(video=0):
            h.update(frame.to_ndarray(format="yuv420p").tobytes())
            h.update(str(frame.pts).encode())
            n += 1
    return h.hexdigest(), n


def compute(workdir: Path) -> dict[str, Any]:
    """Run the sample through the CLI in a child process and digest its outputs."""
    out = workdir / "out"
    subprocess.run(
        [sys.executable, "-m", "stabcli", "stabilize", str(SAMPLE / "flight.mp4"),
         "--controls", str(SAMPLE / "controls.csv"), "-o", str(out), "-q", "--no-side-by-side"],
        check=True,
    )
    # Paths name where the clone and the temporary folder are (the identified
    # model's description names the input): the digest must not depend on them.
    text = (out / "flight.summary.json").read_text().replace(str(SAMPLE), "<sample>").replace(str(workdir), "<work>")
    summary = json.loads(text)
    summary = _strip(summary)
    summary["controls"].pop("source", None)
    frames, count = frames_digest(out / "flight.stabilized.mp4")
    return {
        "params_csv_sha256": hashlib.sha256((out / "flight.params.csv").read_bytes()).hexdigest(),
        "summary_sha256": hashlib.sha256(json.dumps(summary, sort_keys=True).encode()).hexdigest(),
        "frames_sha256": frames,
        "frames": count,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--update", action="store_true", help="store the new digest")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        digest = compute(Path(tmp))
    print(json.dumps(digest, indent=2))
    if args.update:
        STORED.write_text(json.dumps(digest, indent=2) + "\n")
        print(f"stored in {STORED}")
        return 0
    stored = json.loads(STORED.read_text())
    differs = [k for k in digest if digest[k] != stored.get(k)]
    if differs:
        print("differs from the stored digest: " + ", ".join(differs))
        return 1
    print("identical to the stored digest")
    return 0


if __name__ == "__main__":
    sys.exit(main())
