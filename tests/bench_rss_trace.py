"""A replay with its resident size sampled every 10 s from inside the process; not a test.

    python tests/bench_rss_trace.py LOG.mcap OUT_DIR [replay options...]

Prints VmRSS, VmHWM, RssAnon and RssFile (MB, /proc/self/status, Linux) every 10 s while ``reco-monitor
replay LOG --out OUT_DIR -q --no-rerun [options]`` runs in this process (reco_monitor/RESULTS.md, "Fleet scale").
"""
import sys
import threading
import time

from reco_monitor.cli import main


def status():
    out = {}
    for line in open("/proc/self/status"):
        k = line.split(":")[0]
        if k in ("VmRSS", "VmHWM", "RssAnon", "RssFile"):
            out[k] = int(line.split()[1]) // 1024
    return out


stop = threading.Event()
t0 = time.perf_counter()


def sample():
    while not stop.wait(10):
        print(f"t {time.perf_counter() - t0:7.0f} s", status(), flush=True)


threading.Thread(target=sample, daemon=True).start()
try:
    main(["replay", sys.argv[1], "--out", sys.argv[2], "-q", "--no-rerun", *sys.argv[3:]], standalone_mode=False)
finally:
    stop.set()
    print("end", f"{time.perf_counter() - t0:.0f} s", status(), flush=True)
