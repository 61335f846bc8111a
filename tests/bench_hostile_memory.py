"""Peak memory of whole replays of hostile logs (the bundled model, default options); not a test.

    python tests/bench_hostile_memory.py [WORK_DIR]

Writes a 480x272 log whose every other JPEG header declares 60000x60000 pixels, one whose chunks after the
second declare 8 GiB uncompressed, and the clean log they came from, and prints each replay's own peak resident
memory (VmHWM, MB). The bound the Security section of the README states is 2 GB.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_logs_hostile import chunk_extents, declare_uncompressed, huge_jpeg, write_log  # noqa: E402

from reco.data.synthetic import SITES, SyntheticWorld  # noqa: E402
from reco_monitor.bench import peak_memory_mb  # noqa: E402


def main(work: Path) -> None:
    size = (480, 272)
    sample = SyntheticWorld(SITES["intersection-a"], image_size=size, seed=1).render(1.0)
    jpeg = cv2.imencode(".jpg", cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR))[1].tobytes()
    cams = {"cam0": (sample.K, sample.T_nominal, size)}
    work.mkdir(parents=True, exist_ok=True)
    write_log(work / "huge-image.mcap", cams, [("cam0", huge_jpeg(jpeg) if i % 2 else jpeg, "jpeg") for i in range(40)])
    clean = write_log(work / "clean.mcap", cams, [("cam0", jpeg, "jpeg")] * 40, chunk_duration_s=0.5)
    data = bytearray(clean.read_bytes())
    for offset, _ in chunk_extents(clean)[2:]:
        declare_uncompressed(data, offset, 8 * 2**30)
    (work / "huge-chunk.mcap").write_bytes(bytes(data))
    for name in ("huge-image.mcap", "huge-chunk.mcap", "clean.mcap"):
        figures = peak_memory_mb(work / name)
        print(f"{name:<18} peak {figures['peak_mb']:7.0f} MB  frames {figures['frames']:3d}  "
              f"accounted {figures['frames_accounted']}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="reco-hostile-")))
