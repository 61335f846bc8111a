"""Training on data-set layouts, devices and processes: one batching path for synthetic and exported frames,
the seeded step sampler, ``--device`` errors, and DDP under torchrun (gloo on CPU)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from reco.boxes import wrap_angle
from reco.cli import main
from reco.data.export import export_frames, split_counts
from reco.data.loader import StepBatchSampler, open_source
from reco.data.training import FrameCache, render_synthetic_frames
from reco.model.config import load_config
from reco.train import train

ROOT = Path(__file__).resolve().parents[1]
LOSSES = ("heatmap", "regression", "reprojection", "offset", "total")


def tiny(steps: int, **train_values):
    cfg = load_config("tiny")
    cfg.train.steps = steps
    cfg.train.log_every = 1
    cfg.train.threads = 1
    for key, value in train_values.items():
        setattr(cfg.train, key, value)
    return cfg


def as_dair_stores_it(cache: FrameCache, count: int) -> FrameCache:
    """The first ``count`` frames of ``cache`` as DAIR-V2X-I keeps them: truncation an integer state, which the
    loader reads as 1.0 for any truncated object (the fraction itself is not in the files), and the yaw wrapped
    into [-pi, pi) (the same box; a yaw 2 pi away rounds otherwise in the float32 losses, and the rounding
    flipped a discrete choice of the training at step 12 of 50, after which the two runs part)."""
    n = slice(0, count)
    truncation = [(t > 0).astype(np.float64) for t in cache.truncation[n]]
    boxes_3d = []
    for boxes in cache.boxes_3d[n]:
        boxes = np.array(boxes, np.float64)
        boxes[:, 6] = wrap_angle(boxes[:, 6])
        boxes_3d.append(boxes)
    return FrameCache(cache.images[n], cache.K[n], cache.T_true[n], boxes_3d, cache.classes[n],
                      cache.boxes_2d[n], truncation, cache.occlusion[n], cache.T_site[n])


def losses_of(run_dir: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{"step": r["step"], **{k: r[k] for k in LOSSES}} for r in rows]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Ten frames of the tiny config (no pose jitter: T_true = T_site) exported losslessly as DAIR-V2X-I and
    Rope3D (8 train, 2 val), and the cache they came from."""
    cfg = load_config("tiny")
    cache = render_synthetic_frames(cfg.data, 10, tuple(cfg.model.image_size), seed=0)
    root = tmp_path_factory.mktemp("exported")
    export_frames(cache, root / "dair", "dair", val_fraction=0.2, lossless=True)
    export_frames(cache, root / "rope3d", "rope3d", val_fraction=0.2, lossless=True)
    return cache, root


def test_step_sampler_visits_each_epoch_as_a_seeded_permutation_whatever_the_world_size():
    one = StepBatchSampler(10, 4, seed=7, start_step=0, steps=6)
    assert one.steps_per_epoch == 2  # 10 // 4: the last two frames of each permutation are left out
    batches = list(one)
    assert len(batches) == 6 and all(len(b) == 4 for b in batches)
    for epoch in range(3):
        seen = batches[2 * epoch] + batches[2 * epoch + 1]
        assert len(set(seen)) == 8  # no frame twice within an epoch
    assert batches[0:2] != batches[2:4]  # reshuffled every epoch
    assert list(StepBatchSampler(10, 4, seed=7, start_step=3, steps=6)) == batches[3:]  # resume: same batches
    shares = [list(StepBatchSampler(10, 4, 7, 0, 6, rank=r, world_size=2)) for r in range(2)]
    assert [a + b for a, b in zip(*shares)] == batches  # two processes: the two halves of the same batches
    assert list(StepBatchSampler(3, 4, 0, 0, 1))[0] != []  # fewer frames than a batch: they repeat
    with pytest.raises(ValueError, match="divide"):
        StepBatchSampler(10, 4, 0, 0, 1, rank=0, world_size=3)


def test_open_source_finds_the_exported_splits(exported):
    cache, root = exported
    size = tuple(load_config("tiny").model.image_size)
    train_count, val_count = split_counts(len(cache), 0.2)
    for fmt in ("dair", "rope3d"):
        assert len(open_source(f"{fmt}:{root / fmt}", size, "train")) == train_count
        assert len(open_source(f"{fmt}:{root / fmt}", size, "val")) == val_count
    frame = open_source(f"dair:{root / 'dair'}", size, "train")[3]
    assert np.array_equal(frame.image, cache.images[3])  # lossless export: the same pixels
    with pytest.raises(ValueError, match="not a folder"):
        open_source(f"dair:{root / 'nowhere'}", size)
    with pytest.raises(ValueError, match="split"):
        open_source(f"dair:{root}", size)  # no split file there


def test_paper_r50_config_takes_a_dair_source(exported):
    from reco.model.config import override_config

    _, root = exported
    cfg = override_config(load_config("paper-r50"), [f'data.source="dair:{root / "dair"}"'])
    assert cfg.model.backbone_depth == 50 and tuple(cfg.model.image_size) == (1536, 864)
    assert cfg.train.given == "error" and cfg.train.lambda_offset == 0.0 and cfg.train.workers > 0
    frames = open_source(cfg.data.source, tuple(cfg.model.image_size), "train", cfg.data.split_file)
    assert len(frames) == 8 and frames[0].image.shape == (864, 1536, 3)


def test_evaluate_reads_the_val_split_of_an_exported_set(exported):
    from reco.evaluate import frames_from_source

    cache, root = exported
    cfg = load_config("tiny")
    for fmt in ("dair", "rope3d"):
        frames = frames_from_source(f"{fmt}:{root / fmt}", cfg)
        assert len(frames) == 2 and np.array_equal(frames.images, cache.images[8:])  # the last 20 %: val
    assert len(frames_from_source(f"dair:{root / 'dair'}", cfg, split="all")) == 10


def _same_losses_from_dair_and_synthetic(exported, tmp_path, steps, workers):
    """Training from ``dair:`` on an exported set (``workers`` DataLoader workers) and from the cache of the same frames
    (no workers) gives the same losses step by step.

    The exported set knows only T_true as calibration, while the cache also holds the site's nominal T_site:
    the tiny config has no pose jitter (T_true = T_site) and hands the model T_true minus a drawn error
    (train.given = "error"), so both paths hand the model the same extrinsics. Pixels are exact (PNG); DAIR
    stores truncation as a state, so the cache side uses the truncation the files can hold (as_dair_stores_it)."""
    cache, root = exported
    train_count, _ = split_counts(len(cache), 0.2)
    cfg = tiny(steps, workers=0)
    train(cfg, tmp_path / "synthetic", resume=False, cache=as_dair_stores_it(cache, train_count))
    cfg = tiny(steps, workers=workers)
    cfg.data.source = f"dair:{root / 'dair'}"
    train(cfg, tmp_path / "dair", resume=False)
    a, b = losses_of(tmp_path / "synthetic"), losses_of(tmp_path / "dair")
    assert [r["step"] for r in a] == [r["step"] for r in b] == list(range(1, steps + 1))
    for ra, rb in zip(a, b):
        for k in LOSSES:
            assert ra[k] == pytest.approx(rb[k], rel=1e-5, abs=1e-7), (ra["step"], k)
    return a


def test_dair_and_synthetic_paths_give_the_same_losses_for_a_few_steps(exported, tmp_path):
    _same_losses_from_dair_and_synthetic(exported, tmp_path, 3, workers=0)


@pytest.mark.slow
def test_dair_and_synthetic_paths_give_the_same_losses_for_50_steps(exported, tmp_path):
    rows = _same_losses_from_dair_and_synthetic(exported, tmp_path, 50, workers=2)
    assert rows[-1]["total"] < rows[0]["total"]  # and it learns


def test_rope3d_source_trains_and_resumes(exported, tmp_path):
    _, root = exported
    cfg = tiny(4, checkpoint_every=2)
    cfg.data.source = f"rope3d:{root / 'rope3d'}"
    result = train(cfg, tmp_path, resume=False, stop_at_step=2)
    assert result["step"] == 2 and not result["finished"]
    result = train(cfg, tmp_path, resume=True)
    assert result["finished"] and (tmp_path / "model.pt").is_file()
    assert [r["step"] for r in losses_of(tmp_path)] == [1, 2, 3, 4]


def test_cli_trains_on_an_exported_dair_set(exported, tmp_path):
    _, root = exported
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["train", "--config", "tiny", "--data", f"dair:{root / 'dair'}",
                                       "--device", "cpu", "--workers", "1", "--run-dir", str(out),
                                       "--set", "train.steps=2", "--set", "train.threads=1"])
    assert result.exit_code == 0, result.output
    assert "finished at step 2" in result.output
    assert json.loads((out / "config.json").read_text())["data"]["source"] == f"dair:{root / 'dair'}"


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a CUDA GPU")
@pytest.mark.parametrize("command", [["train", "--config", "tiny"], ["evaluate", "--limit", "1"]])
def test_device_cuda_without_a_gpu_is_a_one_line_error(command, tmp_path):
    result = CliRunner().invoke(main, [*command, "--device", "cuda"])
    assert result.exit_code == 1 and result.output.count("\n") == 1, result.output
    assert "--device cuda" in result.output and "no CUDA device" in result.output


def test_a_missing_data_set_is_a_one_line_error(tmp_path):
    result = CliRunner().invoke(main, ["train", "--config", "tiny", "--data", f"dair:{tmp_path / 'none'}"])
    assert result.exit_code == 1 and result.output.count("\n") == 1 and "not a folder" in result.output


# ----------------------------------------------------------------------------------------- torchrun (gloo)


def torchrun(*args: str, processes: int = 2, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join([str(ROOT), str(ROOT / "tests")])}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={processes}", *args]
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return done


@pytest.mark.slow
def test_all_reduced_gradient_of_two_processes_is_the_gradient_of_the_joined_batch(tmp_path):
    """Two processes, two frames each, BatchNorm in eval mode: DDP's averaged gradient equals one process's
    gradient of the four frames, because the summed losses are divided by the joined batch's counts
    (reco.distributed); dividing by each process's own counts would not give it."""
    from ddp_probe import step_gradients

    from reco.distributed import Distributed

    torchrun("tests/ddp_probe.py", str(tmp_path / "grads.pt"))
    probe = torch.load(tmp_path / "grads.pt", weights_only=True)
    single = step_gradients(Distributed())
    assert probe["world_size"] == 2 and set(probe["joined"]) == set(single)
    for name, grad in single.items():
        scale = float(grad.abs().max()) + 1e-8
        assert torch.allclose(probe["joined"][name], grad, rtol=1e-4, atol=1e-4 * scale), name
    worst = max(float((probe["local"][n] - g).abs().max() / (g.abs().max() + 1e-8)) for n, g in single.items())
    assert worst > 1e-2  # the per-process normalisation is measurably different


@pytest.mark.slow
def test_distributed_run_resumes_where_it_stopped_with_two_processes_or_one(tmp_path):
    """``reco train`` under torchrun: only rank 0 writes; a run stopped at step 3 and resumed (two processes)
    logs the losses of the run that never stopped; the step-3 checkpoint also resumes in one process."""
    common = ["-m", "reco.cli", "train", "--config", "tiny", "--device", "cpu", "--set", "train.steps=6",
              "--set", "train.log_every=1", "--set", "train.checkpoint_every=100", "--set", "train.threads=1"]
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    done = torchrun(*common, "--run-dir", str(whole))
    assert done.stdout.count("finished at step 6") == 1  # printed by rank 0 only
    torchrun(*common, "--run-dir", str(parts), "--stop-at-step", "3")
    assert torch.load(parts / "last.pt", weights_only=True)["world_size"] == 2
    alone = tmp_path / "alone"
    shutil.copytree(parts, alone)
    torchrun(*common, "--run-dir", str(parts))
    a, b = losses_of(whole), losses_of(parts)
    assert [r["step"] for r in b] == [1, 2, 3, 4, 5, 6]
    for ra, rb in zip(a, b):
        for k in LOSSES:
            assert ra[k] == pytest.approx(rb[k], rel=1e-5, abs=1e-7), (ra["step"], k)
    cfg = load_config("tiny")
    cfg.train.steps, cfg.train.log_every, cfg.train.checkpoint_every, cfg.train.threads = 6, 1, 100, 1
    result = train(cfg, alone, resume=True)
    assert result["finished"] and result["world_size"] == 1
    assert [r["step"] for r in losses_of(alone)] == [1, 2, 3, 4, 5, 6]
