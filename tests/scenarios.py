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


#: Light at different times of day (reco.data.synthetic.Appearance keys): the baseline's morning, and others.
LIGHT = {
    "morning": {"sun_elevation_deg": 25.0, "sun_azimuth_deg": 100.0, "brightness": 0.95, "color_temperature_k": 5200.0},
    "early": {"sun_elevation_deg": 8.0, "sun_azimuth_deg": 80.0, "brightness": 0.7, "color_temperature_k": 3800.0},
    "noon": {"sun_elevation_deg": 50.0, "sun_azimuth_deg": 200.0, "brightness": 1.15, "color_temperature_k": 6200.0},
    "afternoon": {"sun_elevation_deg": 20.0, "sun_azimuth_deg": 250.0, "brightness": 0.85,
                  "color_temperature_k": 4500.0},
    "wet": {"sun_elevation_deg": 45.0, "sun_azimuth_deg": 170.0, "brightness": 1.1, "wet": True},
    "dusk": {"sun_elevation_deg": 5.0, "sun_azimuth_deg": 260.0, "brightness": 0.6, "color_temperature_k": 3200.0,
             "dusk": True},
}


def camera_log(start_utc: str, seed: int, light: str = "morning", camera: str = "cam0",
               site: str = '"intersection-b"', steps: dict[str, float] | None = None, duration_s: float = 20,
               fps: float = 5) -> str:
    """One camera's log (480x272) starting at ``start_utc`` with traffic ``seed`` under :data:`LIGHT` ``light``;
    ``steps``: axis -> amplitude of a step present from the first frame (a change since an earlier log)."""
    look = "\n".join(f"{k} = {str(v).lower() if isinstance(v, bool) else v}" for k, v in LIGHT[light].items())
    perturbations = "".join(f"""
[[camera.perturbation]]
kind = "step"
axis = "{axis}"
start_s = 0.0
amplitude = {amplitude}
""" for axis, amplitude in (steps or {}).items())
    return f"""
duration_s = {duration_s:g}
fps = {fps:g}
seed = {seed}
image_size = [480, 272]
start_utc = "{start_utc}"
[appearance]
{look}
[[camera]]
name = "{camera}"
site = {site}
{perturbations}"""
