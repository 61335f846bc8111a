"""The bundled model's near/far boundary and region offsets on sloped sites against their true grade breaks;
not a test.

    python tests/bench_sloped_boundary.py [SEED] [FRAMES]

Renders (or reads from the cache) the validation split ``synthetic:val:SEED`` and its sloped twin
``synthetic:val-sloped:SEED`` (the same traffic, times and poses; every site on a profile drawn per site), hands
the model each frame's true pose (no calibration error) and prints, per site, the true grade break
(``Site.grade_break_m``), the median predicted boundary, and the median near and far offsets (pitch in degrees,
tz in metres) on flat and on sloped ground, as a Markdown table (reco/RESULTS.md).
"""
import sys

import numpy as np
import torch

from reco.data.training import SLOPED_TAG, parse_sites, site_for_frame
from reco.evaluate import predict, validation_frames
from reco.model.checkpoint import load_model

seed = int(sys.argv[1]) if len(sys.argv) > 1 else 1003
count = int(sys.argv[2]) if len(sys.argv) > 2 else 100
torch.set_num_threads(1)
model, cfg, _ = load_model(None)
model.set_precision("auto").optimize_for_inference()
base, _ = parse_sites(cfg.data.sites)
found = {}
for sloped in (False, True):
    frames = validation_frames(cfg, count=count, seed=seed, sloped=sloped)
    sites = [site_for_frame(i, seed, base + (SLOPED_TAG if sloped else "")) for i in range(len(frames))]
    for start in range(0, len(frames), 8):
        idx = np.arange(start, min(start + 8, len(frames)))
        _, offsets, boundaries = predict(model, torch.from_numpy(frames.images[idx]),
                                         torch.from_numpy(frames.K[idx]).float(),
                                         torch.from_numpy(frames.T_true[idx]).float())
        for j, i in enumerate(idx):
            key = sites[i].name.removesuffix("-sloped")
            entry = found.setdefault(key, {}).setdefault(sloped, {"b": [], "near": [], "far": []})
            entry["b"].append(float(boundaries[j, 0]))
            entry["near"].append(offsets[j, 0].numpy())
            entry["far"].append(offsets[j, -1].numpy())
            if sloped:
                found[key]["break"] = sites[i].grade_break_m
                found[key]["grades"] = sites[i].ground.grades_pct

print(f"validation seed {seed}, {count} frames each, model handed the true pose (no calibration error)\n")
print("| site | true grade break (m) | grades (%) | frames | boundary flat / sloped (m) | "
      "pitch near/far flat (deg) | pitch near/far sloped (deg) | tz near/far flat (m) | tz near/far sloped (m) |")
print("|---|---|---|---|---|---|---|---|---|")
for name, entry in found.items():
    flat, slope = entry[False], entry[True]

    def med(e, region, axis, scale=1.0):
        return float(np.median(np.stack(e[region])[:, axis])) * scale

    deg = 180.0 / np.pi
    print(f"| {name} | {entry['break']:.1f} | {', '.join(f'{g:+.1f}' for g in entry['grades'])} | {len(flat['b'])} | "
          f"{np.median(flat['b']):.1f} / {np.median(slope['b']):.1f} | "
          f"{med(flat, 'near', 1, deg):+.3f} / {med(flat, 'far', 1, deg):+.3f} | "
          f"{med(slope, 'near', 1, deg):+.3f} / {med(slope, 'far', 1, deg):+.3f} | "
          f"{med(flat, 'near', 5):+.3f} / {med(flat, 'far', 5):+.3f} | "
          f"{med(slope, 'near', 5):+.3f} / {med(slope, 'far', 5):+.3f} |")
