"""How much AP any near/far compensation could win on the sloped world (issue 21's ceiling); not a test.

    python tests/bench_sloped_ceiling.py [SEED] [FRAMES] [HEIGHT_SCALE]

Renders (or reads from the cache) ``synthetic:val-sloped:SEED`` and its flat twin ``synthetic:val:SEED`` (the
same traffic, times and poses), hands the bundled model each frame's true pose (no calibration error) and
replaces its predicted offsets with **oracle** ones before the BEV sampling:

* ``flat``: both regions at the true pose (the flat-ground geometry: what one global correction can do at best
  when the pose itself is right);
* ``oracle-far``: the near region at the true pose, the far region (beyond the site's true grade break, hard
  gate) at the pose relative to the plane fitted to the ground beyond the break: the BEV cells there are
  sampled on that plane, and the far detections are lifted onto it (the head, trained on flat ground, puts a
  box's centre at its height above the BEV plane).

Prints car AP3D (easy / moderate / hard, KITTI AP|R40) of each, on sloped and on flat frames. HEIGHT_SCALE
(default 1) multiplies the ground truth's 2D boxes before the difficulty filter: 4 judges the KITTI 2D-height
limits (25 / 40 px) as on the 1920x1080 camera a 480x272 frame stands for, as the paper's data sets do on
their full-resolution images; at 1 the limits of 480x272 pixels leave out nearly every car beyond 50 m. On flat frames
the two oracles are the same geometry (a check); on sloped frames ``oracle-far - flat`` bounds what a learned
far offset can win over the global variant when both know the pose (reco/RESULTS.md, issue 21).
"""
import contextlib
import sys

import numpy as np
import torch

from reco import geometry
from reco.data.synthetic import site_ground_height_m
from reco.data.training import SLOPED_TAG, make_batch, parse_sites, site_for_frame
from reco.evaluate import predict, validation_frames
from reco.evaluation.kitti import evaluate_detections
from reco.model.checkpoint import load_model
from reco.model.config import PerturbConfig


def far_plane(site, cfg) -> np.ndarray | None:
    """(4, 4) the rigid ego-frame motion that carries the plane z = 0 onto the least-squares plane of the
    site's ground beyond its grade break inside the BEV range (None: flat site)."""
    if site.ground is None:
        return None
    xs = np.arange(site.grade_break_m, cfg.bev_x_m[1], 1.0)
    ys = np.arange(cfg.bev_y_m[0], cfg.bev_y_m[1], 1.0)
    x, y = np.meshgrid(xs, ys, indexing="ij")
    z = site_ground_height_m(site, x, y).astype(np.float64)
    A = np.stack([np.ones(x.size), x.ravel(), y.ravel()], axis=1)
    a, b, c = np.linalg.lstsq(A, z.ravel(), rcond=None)[0]
    normal = np.array([-b, -c, 1.0]) / np.sqrt(1.0 + b * b + c * c)
    # rotation taking e_z to the plane's normal with e_x kept in the x-z plane (the grade), then the offset a
    ex = np.array([1.0, 0.0, b]) / np.sqrt(1.0 + b * b)
    ey = np.cross(normal, ex)
    M = np.eye(4)
    M[:3, :3] = np.stack([ex, ey, normal], axis=1)
    M[2, 3] = a
    return M


@contextlib.contextmanager
def oracle_region(model, offsets: torch.Tensor, boundaries: torch.Tensor):
    """``model``'s region head replaced, while inside, by one that returns ``offsets`` (B, 2, 6) and
    ``boundaries`` (B, 1): RECO.forward then samples the BEV through them, everything else as it is."""
    class Oracle(torch.nn.Module):
        def forward(self, features, K, T):
            return offsets, boundaries

    learned = model.region
    model.region = Oracle()
    try:
        yield
    finally:
        model.region = learned


def main(seed: int, count: int, height_scale: float = 1.0) -> None:
    torch.set_num_threads(2)
    model, cfg, _ = load_model(None)
    model.set_precision("auto").optimize_for_inference().eval()
    base, _ = parse_sites(cfg.data.sites)
    rows = []
    for sloped in (True, False):
        frames = validation_frames(cfg, count=count, seed=seed, sloped=sloped)
        sites = [site_for_frame(i, seed, base + (SLOPED_TAG if sloped else "")) for i in range(len(frames))]
        pairs = {"flat": [], "oracle-far": []}
        rng = np.random.default_rng(0)
        for start in range(0, len(frames), 8):
            idx = np.arange(start, min(start + 8, len(frames)))
            batch = make_batch(frames, idx, PerturbConfig(), rng)  # no calibration error: T_given = T_true
            T = batch.T_given.float()
            K = batch.K.float()
            planes = [far_plane(sites[i], model.cfg) for i in idx]
            far = torch.zeros(len(idx), 6)
            for j, M in enumerate(planes):
                if M is not None:
                    T_far = T[j].double() @ torch.from_numpy(M)
                    far[j] = geometry.relative_offset(T[j].double(), T_far).float()
            breaks = torch.tensor([[sites[i].grade_break_m or 1e3] for i in idx], dtype=torch.float32)
            for name in pairs:
                offsets = torch.zeros(len(idx), 2, 6)
                if name == "oracle-far":
                    offsets[:, 1] = far
                with oracle_region(model, offsets, breaks):
                    detections, _, _ = predict(model, batch.images, K, T, "hard")
                for j, det in enumerate(detections):
                    M = planes[j]
                    if name == "oracle-far" and M is not None and len(det["boxes_3d"]):
                        boxes = np.array(det["boxes_3d"], np.float64, copy=True)
                        beyond = np.hypot(boxes[:, 0], boxes[:, 1]) > float(breaks[j, 0])
                        centres = np.c_[boxes[beyond, :3], np.ones(beyond.sum())] @ M.T
                        boxes[beyond, :3] = centres[:, :3]
                        det = dict(det, boxes_3d=boxes)
                    gt = {"boxes_3d": batch.boxes_3d[j], "classes": batch.classes[j],
                          "boxes_2d": np.asarray(batch.boxes_2d[j]) * height_scale, "truncation": batch.truncation[j],
                          "occlusion": batch.occlusion[j]}
                    pairs[name].append((gt, det))
        for name, p in pairs.items():
            car = evaluate_detections(p, classes=tuple(cfg.model.classes))["Car"]
            rows.append(("sloped" if sloped else "flat", name, car))
    print(f"validation seed {seed}, {count} frames each, true pose handed to the model, oracle offsets, "
          f"2D heights x {height_scale:g} for the difficulty\n")
    print("| ground | geometry | Car AP3D e/m/h |")
    print("|---|---|---|")
    for ground, name, car in rows:
        print(f"| {ground} | {name} | {car['easy']:.1f}/{car['moderate']:.1f}/{car['hard']:.1f} |")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 1003, int(sys.argv[2]) if len(sys.argv) > 2 else 100,
         float(sys.argv[3]) if len(sys.argv) > 3 else 1.0)
