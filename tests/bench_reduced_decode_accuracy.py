"""The accuracy cost of the reduced JPEG decode on a full-HD log; not a test.

    python tests/bench_reduced_decode_accuracy.py LOG.mcap

Replays LOG (e.g. ``bench.bench_log(folder, 10.0, (1920, 1080))``) with the bundled model and the default
estimator twice: with the default decode at 1/2, 1/4 or 1/8 scale (``PipelineConfig.reduced_decode_slack``)
and with full decoding (a slack that no reduction meets), and prints the per-frame differences of the
estimator's offsets and both summaries' verdicts and levels (reco_monitor/RESULTS.md, "Fleet scale").
"""
import dataclasses, json, sys, time
import numpy as np
from reco_monitor.logs import open_log
from reco_monitor.monitor import MonitorOptions, monitor_log, summary_dict
from reco_monitor.pipeline import PipelineConfig
from reco_monitor.replay import ReplayOptions, load_replay_model
log = sys.argv[1]
model = load_replay_model(None)
out = {}
for name, slack in (("reduced_1_4", PipelineConfig.reduced_decode_slack), ("full_decode", -10.0)):
    opts = MonitorOptions(ReplayOptions(pipeline=PipelineConfig(reduced_decode_slack=slack)), maps_every=0)
    c = time.process_time()
    r = monitor_log(open_log(log), model, opts)
    est = r.run.estimates_frame(r.regions)
    s = summary_dict(r)["cameras"]["cam0"]
    out[name] = (est, s, time.process_time() - c)
(a, sa, ca), (b, sb, cb) = out["reduced_1_4"], out["full_decode"]
cols = [c for c in a.columns if c.startswith(("near_", "far_"))]
d = (a[cols] - b[cols]).abs()
print("frames", len(a), "CPU s reduced / full:", round(ca, 1), round(cb, 1))
print("per-frame |reduced - full| of the estimator's offsets: median", json.dumps(d.median().round(4).to_dict()))
print("p95", json.dumps(d.quantile(0.95).round(4).to_dict()))
for k in ("verdict", "drift_axes", "onset_s", "persistent_offset", "persistent_offset_sigma"):
    print(k, "reduced:", sa.get(k), "| full:", sb.get(k))
print("tolerances", sa.get("tolerances"))
