"""Scenario texts that several test files simulate (every fixture log is made by the project's simulator)."""

from __future__ import annotations


def yaw_step(duration_s: float = 8, start_s: float = 4.0, image_size: tuple[int, int] = (480, 272)) -> str:
    """One camera at intersection-b, 5 fps, whose yaw steps by 1 deg at ``start_s``."""
    return f"""
duration_s = {duration_s:g}
fps = 5
seed = 3
site = "intersection-b"
image_size = [{image_size[0]}, {image_size[1]}]
[[perturbation]]
kind = "step"
axis = "yaw"
start_s = {start_s:.1f}
amplitude = 1.0
"""


#: A 4 s log of two cameras on one pole: cam0 ramps 0.8 deg in pitch, cam1 (turned 20 deg) holds still.
FLEET_TWO_CAMERAS = """
duration_s = 4
fps = 5
seed = 3
site = "intersection-b"
image_size = [320, 180]
[[camera]]
name = "cam0"
[[camera.perturbation]]
kind = "ramp"
axis = "pitch"
start_s = 1.0
end_s = 2.5
amplitude = 0.8
[[camera]]
name = "cam1"
site = { name = "intersection-b", yaw_deg = -20.0 }
"""
