"""Benchmarks: measured figures returned as plain dicts (the CLI prints them)."""

from __future__ import annotations

import platform
import time

import torch

from reco.data.synthetic import SITES, SyntheticWorld

__all__ = ["machine_description", "bench_render"]


def machine_description() -> str:
    return f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, python {platform.python_version()}"


def bench_render(image_size: tuple[int, int], frames: int = 100, seed: int = 0) -> list[dict]:
    """Rendering speed of every bundled site at ``image_size`` (one core, steady state: the ground texture is warm)."""
    rows = []
    for name in SITES:
        world = SyntheticWorld(name, image_size=image_size, seed=seed)
        world.render(0.0)  # paints and caches the site's ground texture
        objects = 0
        start = time.perf_counter()
        for i in range(frames):
            objects += world.render(0.1 * (i + 1)).num_objects
        elapsed = time.perf_counter() - start
        rows.append({"site": name, "frames": frames, "fps": frames / elapsed, "objects_per_frame": objects / frames})
    return rows
