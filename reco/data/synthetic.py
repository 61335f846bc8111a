"""The synthetic roadside world: the project's embedded data.

A site is a fixed pole-camera installation over a road layout. Its ground (asphalt, lane markings,
stop lines, crosswalks, curbs, sidewalks, verges) is painted once as an orthographic texture, then every
frame warps it into the camera with the exact ground-plane homography of the *true* pose (a sloped site,
``Site.ground``, casts the rays of the pixels that see beyond its flat zone against its height field instead,
and stands its objects on the surface; see ``reco.data.ground``). Vertical
structures (building faces with windows, poles) and traffic (cars, vans, trucks, buses, pedestrians,
cyclists) are shaded cuboids drawn far to near. The same painter pass writes an object-id buffer, from
which occlusion is measured exactly; 2D boxes are the enclosing rectangles of the projected 3D corners
(clipped to the image), truncation the fraction of that rectangle outside the image.

Perturbations are calibration errors: the image is rendered at ``apply_offset(T_nominal, offset_true)``
while the sample keeps ``T_nominal`` (see the conventions in the README).

Everything is a deterministic function of (site, seed, time): traffic positions are closed-form in time.
"""

from __future__ import annotations

import functools
import math
import zlib
from dataclasses import dataclass, field, replace
from typing import Iterator

import cv2
import numpy as np
import torch

from reco import geometry
from reco.boxes import box_corners
from reco.data.ground import GroundCast, GroundProfile, cast_rays_to_ground, ground_height_m, hides_ground, \
    random_ground_profile
from reco.sample import Sample

__all__ = [
    "Site",
    "SITES",
    "SLOPED_SITES",
    "SLOPED_SUFFIX",
    "GroundProfile",
    "GroundCast",
    "bundled_site",
    "sloped_variant",
    "flat_variant",
    "site_ground_height_m",
    "site_with_overrides",
    "random_site",
    "SyntheticWorld",
    "RENDERER_VERSION",
    "Appearance",
    "APPEARANCE_RANGES",
    "intrinsics_for",
]

FULL_SIZE = (1920, 1080)
#: Changes whenever the same scenario renders other pixels (simulated logs are cached under it). 2: polygons
#: (vehicles, buildings, their windows) have anti-aliased edges, as a lens and a pixel's area give a real
#: camera's; filled pixel-or-nothing they jump a whole pixel at a time as the camera moves.
RENDERER_VERSION = 2
_LANE_WIDTH_M = 3.5
_TEXTURE_CELL_M = 0.06
_TEXTURE_X_M = (-5.0, 160.0)


# ----------------------------------------------------------------------------- sites


@dataclass(frozen=True)
class Site:
    """A roadside installation: the pole camera and the road layout under it.

    Angles in degrees, lengths in metres, focal length in pixels at 1920x1080. The ego frame is the
    project's: origin on the ground below the camera, x along the camera's heading, y left, z up.

    ``ground``: None (the default) is the plane z = 0 everywhere, rendered by the plane's homography exactly as
    before sloped ground existed; a :class:`GroundProfile` bends the ground beyond a flat zone at the camera's
    foot (``reco.data.ground``). It is left out of the repr, which seeds the site's texture, buildings and
    traffic: a site's sloped variant (:func:`sloped_variant`, named ``<name>-sloped``) has its flat sibling's
    world on a different ground.
    """

    name: str
    height_m: float = 6.0
    depression_deg: float = 12.0
    # Heading of the camera relative to the road axis. Keep 0 for the project's ego frame (x = the camera's
    # heading); a non-zero value makes ego x the road axis instead (useful to test a misaligned frame).
    yaw_deg: float = 0.0
    roll_deg: float = 0.0
    focal_px: float = 2000.0
    layout: str = "intersection"  # intersection | straight | t-junction
    lanes_per_direction: int = 2
    road_offset_m: float = 0.0  # lateral position of the road centre line (ego y)
    cross_road_x_m: float = 45.0  # distance to the cross road (intersection, t-junction)
    median_m: float = 0.0
    buildings: bool = True
    traffic_per_lane: float = 6.0  # mean vehicles per lane over the 180 m in view
    pedestrians: int = 6
    cyclists: int = 2
    sun_azimuth_deg: float = 135.0
    sun_elevation_deg: float = 40.0
    brightness: float = 1.0
    ground: GroundProfile | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if isinstance(self.ground, dict):  # a scenario file's [site.ground] table
            object.__setattr__(self, "ground", GroundProfile(**{k: tuple(v) if isinstance(v, list) else v
                                                                  for k, v in self.ground.items()}))
        if self.ground is not None and not isinstance(self.ground, GroundProfile):
            raise ValueError(f"site {self.name!r}: ground must be a GroundProfile or None, got {self.ground!r}")
        if not 1.0 <= self.height_m <= 40.0:
            raise ValueError(f"site {self.name!r}: height_m {self.height_m} outside [1, 40] m")
        if not -10.0 <= self.depression_deg <= 60.0:
            raise ValueError(f"site {self.name!r}: depression_deg {self.depression_deg} outside [-10, 60]")
        if self.focal_px <= 0:
            raise ValueError(f"site {self.name!r}: focal_px must be positive")
        if self.layout not in ("intersection", "straight", "t-junction"):
            raise ValueError(f"site {self.name!r}: unknown layout {self.layout!r}")

    @property
    def road_half_width_m(self) -> float:
        return self.lanes_per_direction * _LANE_WIDTH_M + self.median_m / 2

    @property
    def sloped(self) -> bool:
        """Whether the ground is a height field (``ground`` set) rather than the plane z = 0."""
        return self.ground is not None

    @property
    def grade_break_m(self) -> float | None:
        """The true grade break: metres along the camera's nominal viewing direction (on the ground) from its foot
        to where the grade starts to change (the flat zone's end); None on a flat site. The profile runs along
        ego x, which is the heading unless ``yaw_deg`` is set (then the heading meets x = break further on)."""
        if self.ground is None:
            return None
        cos_yaw = math.cos(math.radians(self.yaw_deg))
        return self.ground.break_m / cos_yaw if cos_yaw > 1e-6 else math.inf


def site_ground_height_m(site: Site, x_m, y_m) -> np.ndarray:
    """Ground height (metres, ego z) of ``site`` at ego (``x_m``, ``y_m``) (broadcast arrays, metres); zeros on a
    flat site, else :func:`reco.data.ground.ground_height_m` with the crown on the site's road centre line."""
    if site.ground is None:
        x, y = np.broadcast_arrays(np.asarray(x_m), np.asarray(y_m))
        return np.zeros(x.shape, np.result_type(x.dtype, y.dtype, np.float32))
    return ground_height_m(site.ground, x_m, y_m, site.road_offset_m, site.road_half_width_m)


#: Name suffix of a site's sloped variant: ``<name>-sloped`` shares ``<name>``'s texture, buildings and traffic.
SLOPED_SUFFIX = "-sloped"


def sloped_variant(site: Site, profile: GroundProfile) -> Site:
    """``site`` on the ground ``profile``, named ``<name>-sloped`` (same camera, layout and world)."""
    if not isinstance(profile, GroundProfile):
        raise TypeError(f"profile must be a GroundProfile, got {type(profile).__name__}")
    base = flat_variant(site)
    return replace(base, name=base.name + SLOPED_SUFFIX, ground=profile)


def flat_variant(site: Site) -> Site:
    """The flat sibling of a sloped site (its ``-sloped`` suffix dropped, ground None); a flat site itself."""
    if site.ground is None:
        return site
    return replace(site, name=site.name.removesuffix(SLOPED_SUFFIX), ground=None)


SITES: dict[str, Site] = {
    s.name: s
    for s in (
        Site("intersection-a", height_m=6.5, depression_deg=12.0, layout="intersection", lanes_per_direction=2,
             road_offset_m=-2.0, cross_road_x_m=48.0, sun_azimuth_deg=140.0),
        Site("intersection-b", height_m=5.0, depression_deg=16.0, layout="intersection", lanes_per_direction=1,
             road_offset_m=1.5, cross_road_x_m=32.0, traffic_per_lane=5.0, pedestrians=10, sun_azimuth_deg=60.0,
             brightness=0.9),
        Site("highway-c", height_m=8.0, depression_deg=8.0, layout="straight", lanes_per_direction=3,
             median_m=3.0, road_offset_m=-4.0, buildings=False, traffic_per_lane=7.0, pedestrians=0, cyclists=0,
             sun_azimuth_deg=220.0, sun_elevation_deg=30.0),
        Site("junction-d", height_m=4.5, depression_deg=19.0, layout="t-junction", lanes_per_direction=1,
             road_offset_m=0.5, cross_road_x_m=26.0, traffic_per_lane=4.5, pedestrians=8, sun_azimuth_deg=300.0,
             brightness=1.1),
        Site("boulevard-e", height_m=7.0, depression_deg=10.0, layout="intersection", lanes_per_direction=3,
             median_m=4.0, road_offset_m=3.0, cross_road_x_m=70.0, traffic_per_lane=5.5, sun_azimuth_deg=20.0,
             sun_elevation_deg=55.0),
    )
}


#: Sloped siblings of the bundled sites (``<name>-sloped``): the same cameras, layouts and worlds on hand-made
#: profiles, crests and sags, none of which hides ground from its camera.
SLOPED_SITES: dict[str, Site] = {
    s.name: s
    for s in (
        sloped_variant(SITES["intersection-a"], GroundProfile(breaks_m=(35.0, 100.0), grades_pct=(5.0, 1.0),
                                                              curve_m=(30.0, 40.0), cross_slope_pct=1.0,
                                                              camber_pct=2.0)),
        sloped_variant(SITES["intersection-b"], GroundProfile(breaks_m=(30.0,), grades_pct=(-3.0,), curve_m=(40.0,),
                                                              cross_slope_pct=-1.0, camber_pct=2.0)),
        sloped_variant(SITES["highway-c"], GroundProfile(breaks_m=(60.0, 130.0), grades_pct=(3.0, -2.0),
                                                         curve_m=(40.0, 50.0), camber_pct=2.5)),
        sloped_variant(SITES["junction-d"], GroundProfile(breaks_m=(45.0, 100.0), grades_pct=(-2.0, 2.0),
                                                          curve_m=(30.0, 40.0), cross_slope_pct=1.5,
                                                          camber_pct=1.5)),
        sloped_variant(SITES["boulevard-e"], GroundProfile(breaks_m=(80.0,), grades_pct=(7.0,), curve_m=(50.0,),
                                                           cross_slope_pct=-1.5, camber_pct=2.0)),
    )
}


def bundled_site(name: str) -> Site:
    """A bundled site by name: one of ``SITES`` (flat) or of ``SLOPED_SITES`` (``<name>-sloped``)."""
    if name in SITES:
        return SITES[name]
    if name in SLOPED_SITES:
        return SLOPED_SITES[name]
    raise ValueError(f"unknown site {name!r}; bundled sites: {', '.join(SITES)} (and their {SLOPED_SUFFIX} variants)")


def site_with_overrides(name: str, overrides: dict) -> Site:
    """A bundled site with some fields replaced (the scenario file's ``[site]`` table)."""
    base = bundled_site(name)
    known = set(Site.__dataclass_fields__) - {"name"}
    unknown = set(overrides) - known
    if unknown:
        raise ValueError(f"unknown site key(s) {sorted(unknown)}; known: {sorted(known)}")
    return replace(base, **overrides)


def random_site(rng: np.random.Generator, name: str = "random", sloped: bool = False) -> Site:
    """A plausible random installation (training diversity): 4-8 m high, 6-20 deg down, varied layouts.

    ``sloped``: also draw a ground profile (:func:`reco.data.ground.random_ground_profile`), *after* the site's own
    draws, so the site is the one the same rng gives with ``sloped=False``, on sloped ground (same name, same
    world); the flat draw is unchanged.
    """
    layout = str(rng.choice(["intersection", "straight", "t-junction"], p=[0.5, 0.25, 0.25]))
    lanes = int(rng.integers(1, 4))
    site = Site(
        name=name,
        height_m=float(rng.uniform(4.0, 8.0)),
        depression_deg=float(rng.uniform(6.0, 20.0)),
        roll_deg=float(rng.normal(0.0, 0.5)),
        focal_px=float(rng.uniform(1700.0, 2300.0)),
        layout=layout,
        lanes_per_direction=lanes,
        road_offset_m=float(rng.uniform(-5.0, 5.0)),
        cross_road_x_m=float(rng.uniform(25.0, 75.0)),
        median_m=float(rng.choice([0.0, 0.0, 2.0, 4.0])),
        buildings=bool(rng.random() < 0.75),
        traffic_per_lane=float(rng.uniform(3.0, 9.0)),
        pedestrians=int(rng.integers(0, 12)),
        cyclists=int(rng.integers(0, 4)),
        sun_azimuth_deg=float(rng.uniform(0.0, 360.0)),
        sun_elevation_deg=float(rng.uniform(20.0, 65.0)),
        brightness=float(rng.uniform(0.75, 1.2)),
    )
    if not sloped:
        return site
    profile = random_ground_profile(rng, site.height_m, site.road_offset_m, site.road_half_width_m)
    return replace(site, ground=profile)


# ----------------------------------------------------------------------------- appearance (light and weather)

#: Allowed range of each numeric :class:`Appearance` field (inclusive; brightness must be above 0).
APPEARANCE_RANGES: dict[str, tuple[float, float]] = {
    "sun_elevation_deg": (0.0, 90.0),
    "sun_azimuth_deg": (-360.0, 360.0),
    "brightness": (0.0, 4.0),
    "color_temperature_k": (1500.0, 15000.0),
}
_NEUTRAL_K = 6500.0
_DUSK_LIGHT = 0.16  # global light at dusk, relative to the day's
_DUSK_NOISE_GAIN = 2.5  # sensor gain at dusk: the noise grows by this factor
_DUSK_SKY_HORIZON = np.array([64.0, 54.0, 72.0], np.float32)  # final sky colours at dusk (before brightness)
_DUSK_SKY_ZENITH = np.array([12.0, 17.0, 40.0], np.float32)
_SHADOW_DEPTH = 0.55  # fraction of the ground's light a cast shadow takes away (sun high enough; ambient stays)
_WATER_F0 = 0.02  # Fresnel reflectance of water at normal incidence


@dataclass(frozen=True)
class Appearance:
    """Light and weather of a render (a scenario's ``[appearance]``). The default renders exactly today's images.

    Attributes:
        sun_elevation_deg: sun above the horizon, 0-90 deg.  sun_azimuth_deg: counter-clockwise from the site's ego
            x seen from above (the camera's heading when the site's ``yaw_deg`` is 0, else the road axis): 0 the sun
            faces such a camera, 180 it is behind it, 90 on its left. Either one set: the
            faces are shaded by that sun (the other angle from the site) and buildings, poles and traffic cast
            shadows on the ground (their boxes projected along the sun onto z = 0; the ambient light stays).
            Both None: the site's sun shades the faces and nothing casts a shadow (today's images).
        brightness: scales the radiance (1.0 = today's) before the sensor clips at 255.
        color_temperature_k: colour temperature of the light, 1500-15000 K; the camera's white balance is fixed
            at 6500 K (neutral), so lower is warmer (orange), higher bluer.
        wet: a wet road: darker, more saturated ground (asphalt most) that mirrors the sky, buildings and
            traffic (a mirrored render, Fresnel-weighted, smeared vertically into streaks).
        dusk: low light (x0.16), a dark sky, the sensor's noise x2.5, headlights and taillights on the traffic
            with their light on the road ahead.
    """

    sun_elevation_deg: float | None = None
    sun_azimuth_deg: float | None = None
    brightness: float = 1.0
    color_temperature_k: float = _NEUTRAL_K
    wet: bool = False
    dusk: bool = False

    def __post_init__(self) -> None:
        for name, (lo, hi) in APPEARANCE_RANGES.items():
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"appearance {name} must be a finite number, got {value!r}")
            if not lo <= value <= hi or (name == "brightness" and value <= 0):
                bound = f"(0, {hi:g}]" if name == "brightness" else f"[{lo:g}, {hi:g}]"
                raise ValueError(f"appearance {name} {value:g} outside {bound}")
        for name in ("wet", "dusk"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"appearance {name} must be true or false, got {getattr(self, name)!r}")

    @property
    def is_default(self) -> bool:
        """Whether this renders today's images (no shadows, daylight, neutral, dry)."""
        return self == Appearance()

    @property
    def casts_shadows(self) -> bool:
        return self.sun_elevation_deg is not None or self.sun_azimuth_deg is not None

    def white_balance(self) -> np.ndarray:
        """(3,) RGB gains of the light's colour under a 6500 K white balance, at unit luma."""
        gains = _blackbody_rgb(self.color_temperature_k) / _blackbody_rgb(_NEUTRAL_K)
        return (gains / float(gains @ np.array([0.299, 0.587, 0.114]))).astype(np.float32)


def _blackbody_rgb(kelvin: float) -> np.ndarray:
    """Approximate sRGB colour of a black body (Tanner Helland's fit to the CIE data), 0-255."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
    return np.clip(np.array([r, g, b], np.float64), 1.0, 255.0)


def intrinsics_for(site: Site, image_size: tuple[int, int]) -> np.ndarray:
    """(3, 3) intrinsics at ``image_size`` (width, height): the 1920x1080 camera scaled to fit, principal point centred."""
    width, height = image_size
    scale = width / FULL_SIZE[0]
    f = site.focal_px * scale
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def _nominal_T(site: Site) -> np.ndarray:
    return geometry.nominal_extrinsic(
        site.height_m, math.radians(site.depression_deg), math.radians(site.yaw_deg), math.radians(site.roll_deg)
    ).numpy()


def _site_rng(site: Site, salt: str) -> np.random.Generator:
    """The site's seeded stream for ``salt``: keyed by its flat sibling's repr, so a sloped variant shares the
    texture, buildings and traffic of the flat site (a flat site's key is its own repr, as always)."""
    return np.random.default_rng(zlib.crc32(f"{flat_variant(site)!r}/{salt}".encode()))


# ----------------------------------------------------------------------------- ground texture


@dataclass(frozen=True)
class _Texture:
    image: np.ndarray  # (rows, cols, 3) uint8 RGB; row 0 is the far edge, col 0 the left edge
    x_far_m: float
    y_left_m: float
    cell_m: float
    road: np.ndarray | None = None  # (rows, cols) uint8, 255 on asphalt (what a wet road makes shiny)

    def ground_from_texture(self) -> np.ndarray:
        """3x3 map from texture pixel (col, row, 1) to ego ground (x, y, 1)."""
        c = self.cell_m
        return np.array([[0.0, -c, self.x_far_m - 0.5 * c], [-c, 0.0, self.y_left_m - 0.5 * c], [0.0, 0.0, 1.0]])


def _ground_texture(site: Site) -> _Texture:
    """The site's painted ground (a sloped variant's is its flat sibling's: the texture is indexed by ego x, y)."""
    return _painted_texture(flat_variant(site))


@functools.lru_cache(maxsize=16)
def _painted_texture(site: Site) -> _Texture:
    rng = _site_rng(site, "texture")
    x0, x1 = _TEXTURE_X_M
    y_half = 60.0
    cell = _TEXTURE_CELL_M
    rows, cols = int((x1 - x0) / cell), int(2 * y_half / cell)
    tex = _Texture(np.zeros((rows, cols, 3), np.uint8), x1, y_half, cell)

    def px(x_m: float, y_m: float) -> tuple[int, int]:  # ego (x, y) -> texture (col, row)
        return int(round((y_half - y_m) / cell)), int(round((x1 - x_m) / cell))

    def rect(img, xa, xb, ya, yb, color):
        (ca, ra), (cb, rb) = px(xa, ya), px(xb, yb)
        cv2.rectangle(img, (min(ca, cb), min(ra, rb)), (max(ca, cb), max(ra, rb)), color, -1)

    # Verge: grass and dirt, low-frequency colour variation.
    grass = np.array([72, 98, 52], np.float32) * site.brightness
    base = np.empty((rows, cols, 3), np.float32)
    base[:] = grass
    low = cv2.resize(rng.normal(0, 1, (rows // 60 + 2, cols // 60 + 2)).astype(np.float32), (cols, rows))
    base += low[..., None] * np.array([10, 12, 6], np.float32)
    img = base

    yc, half = site.road_offset_m, site.road_half_width_m
    sidewalk = 3.0
    concrete = tuple(float(v) * site.brightness for v in (150, 148, 142))
    asphalt = tuple(float(v) * site.brightness for v in (68, 68, 72))
    white = tuple(float(v) * site.brightness for v in (225, 225, 220))
    yellow = tuple(float(v) * site.brightness for v in (215, 180, 60))
    curb = tuple(float(v) * site.brightness for v in (185, 182, 175))

    # Main road along x, sidewalks both sides.
    rect(img, x0, x1, yc - half - sidewalk, yc + half + sidewalk, concrete)
    rect(img, x0, x1, yc - half, yc + half, asphalt)
    cross = site.layout in ("intersection", "t-junction")
    xc = site.cross_road_x_m
    cross_half = max(1, site.lanes_per_direction - 1) * _LANE_WIDTH_M + _LANE_WIDTH_M
    if cross:
        y_far_left = y_half if site.layout == "intersection" else yc + half + sidewalk
        rect(img, xc - cross_half - sidewalk, xc + cross_half + sidewalk, -y_half, y_far_left, concrete)
        rect(img, xc - cross_half, xc + cross_half, -y_half, y_far_left, asphalt)
        rect(img, xc - cross_half, xc + cross_half, yc - half, yc + half, asphalt)

    # Asphalt grain (fine) and patches (coarse).
    road_mask = (np.abs(img - np.array(asphalt, np.float32)).sum(-1) < 1.0)
    grain = rng.normal(0, 7.0, (rows, cols)).astype(np.float32)
    patches = cv2.resize(rng.normal(0, 1, (rows // 25 + 2, cols // 25 + 2)).astype(np.float32), (cols, rows)) * 6
    img += (np.where(road_mask, grain + patches, grain * 0.6))[..., None]

    def in_junction(x_m: float) -> bool:
        return cross and abs(x_m - xc) < cross_half + 0.5

    # Curbs along the road edges (skip the cross road mouth).
    for side in (-1, 1):
        y_edge = yc + side * half
        for xa in np.arange(x0, x1, 1.0):
            if in_junction(xa + 0.5) and (site.layout == "intersection" or side < 0):
                continue
            rect(img, xa, xa + 1.0, y_edge - 0.12, y_edge + 0.12, curb)

    # Lane markings: dashed lane lines, solid centre line (double yellow or median edges), edge lines.
    dash, gap = 3.0, 6.0
    for direction in (-1, 1):
        for lane in range(1, site.lanes_per_direction):
            y_line = yc + direction * (site.median_m / 2 + lane * _LANE_WIDTH_M)
            for xa in np.arange(x0, x1, dash + gap):
                if not in_junction(xa + dash / 2):
                    rect(img, xa, xa + dash, y_line - 0.08, y_line + 0.08, white)
        y_edge = yc + direction * (half - 0.3)
        for xa in np.arange(x0, x1, 2.0):
            if not in_junction(xa + 1.0):
                rect(img, xa, xa + 2.0, y_edge - 0.08, y_edge + 0.08, white)
    if site.median_m > 0:
        rect(img, x0, x1, yc - site.median_m / 2, yc + site.median_m / 2, concrete)
    else:
        for xa in np.arange(x0, x1, 2.0):
            if not in_junction(xa + 1.0):
                rect(img, xa, xa + 2.0, yc - 0.2, yc - 0.08, yellow)
                rect(img, xa, xa + 2.0, yc + 0.08, yc + 0.2, yellow)

    if cross:
        # Stop lines across the approaching lanes, zebra crosswalks on both sides of the junction.
        for x_edge, sign in ((xc - cross_half, -1), (xc + cross_half, 1)):
            x_stop = x_edge + sign * 4.5
            y_a, y_b = (yc - half, yc) if sign < 0 else (yc, yc + half)
            rect(img, x_stop - 0.25, x_stop + 0.25, y_a, y_b, white)
            for y_s in np.arange(yc - half + 0.3, yc + half - 0.3, 1.0):
                rect(img, x_edge + sign * 1.0, x_edge + sign * 3.8, y_s, y_s + 0.5, white)
        # Cross road centre line.
        y_far_left = y_half if site.layout == "intersection" else yc - half
        for ya in np.arange(-y_half, y_half, 2.0):
            if abs(ya + 1.0 - yc) < half + 0.5 or (site.layout == "t-junction" and ya > yc):
                continue
            rect(img, xc - 0.14, xc + 0.14, ya, ya + 2.0, white)
        del y_far_left

    tex_img = np.clip(img, 0, 255).astype(np.uint8)
    tex_img = cv2.GaussianBlur(tex_img, (3, 3), 0.6)  # anti-alias the painted edges
    return replace(tex, image=tex_img, road=road_mask.astype(np.uint8) * np.uint8(255))


# ----------------------------------------------------------------------------- static structures and traffic


@dataclass(frozen=True)
class _Cuboid:
    center: np.ndarray  # (3,) ego, metres (box centre)
    size_wlh: tuple[float, float, float]  # w (across), l (along heading), h
    yaw: float
    color: tuple[float, float, float]
    object_index: int = -1  # index into the frame's annotations; -1 for static structure
    windows: bool = False
    corners: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "corners", box_corners(np.array([[*self.center, self.size_wlh[0], self.size_wlh[2], self.size_wlh[1], self.yaw]]))[0])


_CLASS_SPECS = {
    # name: (annotation class, (w, l, h) mean, spread, speed m/s)
    "car": ("Car", (1.85, 4.5, 1.5), (0.1, 0.4, 0.1), 11.0),
    "van": ("Car", (2.0, 5.2, 2.1), (0.1, 0.3, 0.15), 10.0),
    "truck": ("Car", (2.5, 9.0, 3.4), (0.1, 1.5, 0.3), 8.5),
    "bus": ("Car", (2.55, 12.0, 3.2), (0.05, 0.5, 0.1), 8.0),
    "pedestrian": ("Pedestrian", (0.6, 0.6, 1.72), (0.08, 0.08, 0.1), 1.3),
    "cyclist": ("Cyclist", (0.65, 1.8, 1.7), (0.05, 0.1, 0.08), 4.5),
}

_VEHICLE_COLORS = [(200, 200, 205), (30, 30, 35), (140, 140, 150), (160, 25, 30), (25, 50, 120), (235, 235, 235),
                   (90, 95, 100), (200, 170, 40), (40, 90, 60), (120, 70, 40)]


@dataclass(frozen=True)
class _Agent:
    kind: str
    size_wlh: tuple[float, float, float]
    color: tuple[float, float, float]
    path_start: np.ndarray  # (2,) where the path starts
    path_dir: np.ndarray  # (2,) unit heading
    path_length_m: float
    phase_m: float  # position along the path at t = 0
    speed_mps: float
    conflict_priority: int  # lower wins when footprints overlap (main road before cross road)


def _lane_centres(site: Site) -> list[tuple[float, int]]:
    """(y of the lane centre, +1 for traffic moving away from the camera, -1 towards)."""
    lanes = []
    for k in range(site.lanes_per_direction):
        offset = site.median_m / 2 + (k + 0.5) * _LANE_WIDTH_M
        lanes.append((site.road_offset_m + offset, -1))  # left side drives towards the camera (right-hand traffic)
        lanes.append((site.road_offset_m - offset, +1))
    return lanes


@functools.lru_cache(maxsize=64)
def _agents(site: Site, seed: int) -> tuple[_Agent, ...]:
    rng = _site_rng(site, f"traffic/{seed}")
    agents: list[_Agent] = []
    x0, x1 = -8.0, 170.0
    vehicle_kinds, vehicle_p = ["car", "van", "truck", "bus"], [0.72, 0.14, 0.09, 0.05]

    def vehicle(kind: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        _, mean, spread, _ = _CLASS_SPECS[kind]
        size = tuple(float(max(0.3, m + s * rng.normal())) for m, s in zip(mean, spread))
        color = _VEHICLE_COLORS[int(rng.integers(len(_VEHICLE_COLORS)))]
        return size, tuple(float(c) for c in color)

    def add_lane(start: np.ndarray, direction: np.ndarray, length: float, count: float, priority: int) -> None:
        n = max(1, int(rng.poisson(count * length / 160.0)))
        speed = float(rng.uniform(0.7, 1.15))
        loop = length + 30.0
        position = float(rng.uniform(0, loop))
        for _ in range(n):
            kind = str(rng.choice(vehicle_kinds, p=vehicle_p))
            size, color = vehicle(kind)
            # One speed per lane: spacing never changes, so vehicles in a lane never overlap.
            agents.append(_Agent(kind, size, color, start, direction, loop, position, speed * 10.0, priority))
            position += size[1] + float(rng.uniform(6.0, 30.0))

    for y_lane, direction in _lane_centres(site):
        start = np.array([x0 if direction > 0 else x1, y_lane])
        add_lane(start, np.array([float(direction), 0.0]), x1 - x0, site.traffic_per_lane, 0)
    if site.layout in ("intersection", "t-junction"):
        xc = site.cross_road_x_m
        for k, sign in ((0, 1), (0, -1)):
            x_lane = xc - sign * (_LANE_WIDTH_M / 2 + k * _LANE_WIDTH_M)
            y_far = 60.0 if site.layout == "intersection" else site.road_offset_m
            start = np.array([x_lane, -60.0 if sign > 0 else y_far])
            length = y_far + 60.0
            add_lane(start, np.array([0.0, float(sign)]), length, site.traffic_per_lane * 0.6, 1)
    # Pedestrians along the sidewalks and over the crosswalks; cyclists near the road edge.
    for _ in range(site.pedestrians):
        kind = "pedestrian"
        size, _ = vehicle(kind)
        color = tuple(float(c) for c in rng.integers(30, 220, 3))
        side = float(rng.choice([-1, 1]))
        y_walk = site.road_offset_m + side * (site.road_half_width_m + 1.5 + rng.uniform(-0.6, 0.6))
        direction = float(rng.choice([-1, 1]))
        start = np.array([x0 if direction > 0 else x1, y_walk])
        agents.append(_Agent(kind, size, color, start, np.array([direction, 0.0]), x1 - x0 + 20,
                             float(rng.uniform(0, x1 - x0)), float(rng.uniform(0.9, 1.6)), 2))
    for _ in range(site.cyclists):
        size, _ = vehicle("cyclist")
        color = tuple(float(c) for c in rng.integers(30, 220, 3))
        y_lane, direction = _lane_centres(site)[int(rng.integers(2)) % len(_lane_centres(site))]
        y_bike = site.road_offset_m + np.sign(y_lane - site.road_offset_m) * (site.road_half_width_m - 0.9)
        start = np.array([x0 if direction > 0 else x1, y_bike])
        agents.append(_Agent("cyclist", size, color, start, np.array([float(direction), 0.0]), x1 - x0 + 20,
                             float(rng.uniform(0, x1 - x0)), float(rng.uniform(3.5, 6.0)), 2))
    return tuple(agents)


@functools.lru_cache(maxsize=16)
def _structures(site: Site) -> tuple[_Cuboid, ...]:
    """Static vertical structure: building faces behind the sidewalks and street-light poles.

    On sloped ground each stands on the surface: a pole (and its arm) raised by the height at its foot, a building
    by the lowest height under its footprint's corners and centre (its base sinks into the rising side of the
    slope rather than float over the falling one)."""
    flat = _flat_structures(flat_variant(site))
    if site.ground is None:
        return flat
    out, base = [], 0.0
    for c in flat:
        if c.windows:  # a building: the lowest ground under its footprint
            foot = np.concatenate([c.corners[:4, :2], c.center[None, :2]])
            base = float(site_ground_height_m(site, foot[:, 0], foot[:, 1]).min())
        elif c.size_wlh[2] >= 1.0:  # a pole: the ground at its foot (its arm, next, hangs at the same height)
            base = float(site_ground_height_m(site, c.center[:1], c.center[1:2])[0])
        out.append(replace(c, center=c.center + np.array([0.0, 0.0, base])))
    return tuple(out)


@functools.lru_cache(maxsize=16)
def _flat_structures(site: Site) -> tuple[_Cuboid, ...]:
    rng = _site_rng(site, "structures")
    out: list[_Cuboid] = []
    yc, half = site.road_offset_m, site.road_half_width_m
    cross = site.layout in ("intersection", "t-junction")
    xc = site.cross_road_x_m
    keep_clear = (xc - 14.0, xc + 14.0)
    if site.buildings:
        for side in (-1, 1):
            x = 8.0 + float(rng.uniform(0, 6))
            while x < 170.0:
                length = float(rng.uniform(12, 30))
                centre_x = x + length / 2
                blocked = cross and (keep_clear[0] - length / 2 < centre_x < keep_clear[1] + length / 2)
                if site.layout == "t-junction" and side < 0:
                    blocked = False
                if not blocked:
                    depth = float(rng.uniform(8, 16))
                    height = float(rng.uniform(7, 24))
                    y_face = yc + side * (half + 3.0 + float(rng.uniform(1.0, 5.0)))
                    centre = np.array([centre_x, y_face + side * depth / 2, height / 2])
                    tone = float(rng.uniform(110, 200))
                    tint = rng.uniform(-20, 20, 3)
                    color = tuple(float(np.clip(tone + t, 40, 240)) * site.brightness for t in tint)
                    out.append(_Cuboid(centre, (depth, length, height), 0.0, color, windows=True))
                x += length + float(rng.uniform(2, 10))
    for side in (-1, 1):
        for x in np.arange(10.0 + rng.uniform(0, 10), 160.0, float(rng.uniform(25, 40))):
            if cross and abs(x - xc) < 8:
                continue
            y = yc + side * (half + 0.8)
            pole_h = float(rng.uniform(7, 10))
            out.append(_Cuboid(np.array([x, y, pole_h / 2]), (0.25, 0.25, pole_h), 0.0, (95.0, 98.0, 100.0)))
            arm = 2.0
            out.append(_Cuboid(np.array([x, y - side * arm / 2, pole_h - 0.1]), (arm, 0.18, 0.15), 0.0,
                               (95.0, 98.0, 100.0)))
    return tuple(out)


def _traffic(site: Site, seed: int, time_s: float) -> list[tuple[str, np.ndarray, tuple, tuple[float, float, float]]]:
    """Objects at ``time_s``: (kind, centre (3,), (w, l, h), colour) and their heading in the centre's 4th slot."""
    placed = []
    for agent in _agents(site, seed):
        s = (agent.phase_m + agent.speed_mps * time_s) % agent.path_length_m
        if s > agent.path_length_m - 30.0 + 1e-9 and agent.kind not in ("pedestrian", "cyclist"):
            continue  # in the hidden part of the loop
        xy = agent.path_start + s * agent.path_dir
        w, l, h = agent.size_wlh
        yaw = math.atan2(agent.path_dir[1], agent.path_dir[0])
        if agent.kind == "pedestrian":
            yaw += 0.3 * math.sin(0.7 * time_s + agent.phase_m)  # people do not walk on rails
        placed.append((agent, np.array([xy[0], xy[1], h / 2]), yaw))
    # Cross-road traffic yields to main-road traffic: drop footprints that would overlap (rare; no signals here).
    placed.sort(key=lambda p: p[0].conflict_priority)
    kept: list = []
    for agent, centre, yaw in placed:
        radius = 0.5 * math.hypot(agent.size_wlh[0], agent.size_wlh[1])
        if any(np.hypot(*(centre[:2] - c[:2])) < radius + 0.5 * math.hypot(a.size_wlh[0], a.size_wlh[1]) + 0.3
               for a, c, _ in kept):
            continue
        kept.append((agent, centre, yaw))
    if site.ground is not None and kept:  # stand on the surface: centre z = h(x, y) + half the height
        xy = np.array([c[:2] for _, c, _ in kept])
        base = site_ground_height_m(site, xy[:, 0], xy[:, 1])
        kept = [(a, np.array([c[0], c[1], float(z) + a.size_wlh[2] / 2]), yaw) for (a, c, yaw), z in zip(kept, base)]
    return kept


# ----------------------------------------------------------------------------- rasterisation


_FACES = (  # corner indices, outward normal index into the list below
    (4, 5, 6, 7),  # top
    (0, 1, 5, 4),  # front (+l)
    (1, 2, 6, 5),  # right (-w)
    (2, 3, 7, 6),  # back
    (3, 0, 4, 7),  # left (+w)
)


def _clip_near(points_cam: np.ndarray, near: float = 0.2) -> np.ndarray:
    """Clip a polygon (N, 3) in camera coordinates to z >= near (Sutherland-Hodgman, one plane)."""
    out = []
    n = len(points_cam)
    for i in range(n):
        a, b = points_cam[i], points_cam[(i + 1) % n]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


class _Camera:
    def __init__(self, K: np.ndarray, T: np.ndarray):
        self.K, self.T = K, T
        self.R, self.t = T[:3, :3], T[:3, 3]
        self.center = -self.R.T @ self.t

    def to_cam(self, pts: np.ndarray) -> np.ndarray:
        return pts @ self.R.T + self.t

    def pix(self, pts_cam: np.ndarray) -> np.ndarray:
        uvw = pts_cam @ self.K.T
        return uvw[:, :2] / uvw[:, 2:3]


_SUBPIXEL_BITS = 4


def _fixed_point(pix: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) as OpenCV's fixed-point polygon vertices (``_SUBPIXEL_BITS`` fraction bits)."""
    scaled = pix * (1 << _SUBPIXEL_BITS)
    if np.abs(scaled).max() > (1 << 26):  # far outside the image (near-plane clipped): keep int32 safe
        scaled = np.clip(scaled, -(1 << 26), 1 << 26)
    return np.round(scaled).astype(np.int32)


def _fill(img: np.ndarray, pix: np.ndarray, color, antialias: bool = False) -> None:
    """Fill the convex polygon ``pix`` (K, 2) pixels; ``antialias``: its edge pixels take their covered share."""
    if antialias and img.dtype != np.uint8:
        _fill_polygons(img, _fixed_point(pix)[None], color)
        return
    cv2.fillConvexPoly(img, _fixed_point(pix), color, lineType=cv2.LINE_AA if antialias else cv2.LINE_8,
                       shift=_SUBPIXEL_BITS)


def _fill_polygons(img: np.ndarray, polygons: np.ndarray, color) -> None:
    """Fill the polygons (P, K, 2) fixed-point vertices with anti-aliased edges, on uint8 or float32 images
    (OpenCV anti-aliases only 8-bit images: a float one is blended through an 8-bit coverage mask)."""
    if img.dtype == np.uint8:
        cv2.fillPoly(img, list(polygons), color, lineType=cv2.LINE_AA, shift=_SUBPIXEL_BITS)
        return
    height, width = img.shape[:2]
    lo = np.floor(polygons.reshape(-1, 2).min(axis=0) / (1 << _SUBPIXEL_BITS)).astype(int) - 1
    hi = np.ceil(polygons.reshape(-1, 2).max(axis=0) / (1 << _SUBPIXEL_BITS)).astype(int) + 2
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(hi[0]), width), min(int(hi[1]), height)
    if x1 <= x0 or y1 <= y0:
        return
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    shift = np.array([x0, y0], np.int32) << _SUBPIXEL_BITS
    cv2.fillPoly(mask, list(polygons - shift), 255, lineType=cv2.LINE_AA, shift=_SUBPIXEL_BITS)
    alpha = mask.astype(np.float32)[..., None] * np.float32(1.0 / 255.0)
    roi = img[y0:y1, x0:x1]
    roi += alpha * (np.asarray(color, np.float32)[: img.shape[2]] - roi)


def _glow(img: np.ndarray, u: float, v: float, radius: float, color) -> None:
    """A lamp at pixel (u, v): a saturated core of ``radius`` pixels and a Gaussian glow added around it."""
    height, width = img.shape[:2]
    reach = int(math.ceil(4 * radius)) + 1
    u0, u1 = max(0, int(u) - reach), min(width, int(u) + reach + 1)
    v0, v1 = max(0, int(v) - reach), min(height, int(v) + reach + 1)
    if u0 >= u1 or v0 >= v1:
        return
    du = np.arange(u0, u1, dtype=np.float32) + 0.5 - np.float32(u)
    dv = np.arange(v0, v1, dtype=np.float32) + 0.5 - np.float32(v)
    r2 = dv[:, None] ** 2 + du[None, :] ** 2
    weight = np.exp(-r2 / np.float32(2 * (1.5 * radius) ** 2))
    weight[r2 <= radius * radius] = 4.0  # the core: saturates
    img[v0:v1, u0:u1] += weight[..., None] * np.asarray(color, np.float32)


class _RayGeometry:
    """Per-pixel rays of a camera: ego z of ``K^-1 [u, v, 1]`` (``dz``), the ray's length, which pixels see the
    sky and the ground's distance haze (as :meth:`SyntheticWorld._render_background` computes them)."""

    def __init__(self, cam: _Camera, image_size: tuple[int, int]):
        width, height = image_size
        k_inv = np.linalg.inv(cam.K)
        a, b, c = cam.R.T[2] @ k_inv
        u = (np.arange(width, dtype=np.float32) + 0.5) * np.float32(a)
        v = (np.arange(height, dtype=np.float32) + 0.5) * np.float32(b) + np.float32(c)
        self.dz = v[:, None] + u[None, :]
        self.ray_norm = np.float32(np.linalg.norm(k_inv @ np.array([width / 2, height / 2, 1.0])))
        self.sky = self.dz >= -1e-4
        fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
        xu = ((np.arange(width, dtype=np.float32) + 0.5 - np.float32(cx)) / np.float32(fx)) ** 2
        yv = ((np.arange(height, dtype=np.float32) + 0.5 - np.float32(cy)) / np.float32(fy)) ** 2
        self.length = np.sqrt(yv[:, None] + xu[None, :] + np.float32(1.0))
        distance = np.float32(cam.center[2]) * self.ray_norm / np.maximum(-self.dz, np.float32(1e-4))
        self.fog = 1.0 - np.exp(-distance / np.float32(450.0))


def _cells(coarse: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """For pixels 0..size-1: the index (size,) of the coarse interval holding each (into ``coarse``, increasing
    pixel positions from 0 to size - 1) and the weight (size,) of its right end."""
    pixels = np.arange(size, dtype=np.float64)
    index = np.clip(np.searchsorted(coarse, pixels, side="right") - 1, 0, max(len(coarse) - 2, 0))
    if len(coarse) < 2:
        return index, np.zeros(size)
    return index, (pixels - coarse[index]) / (coarse[index + 1] - coarse[index])


@dataclass(frozen=True)
class _SurfaceView:
    """A sloped site's frame: the rows ``[0, band)`` that see beyond the flat zone (the rows below are the
    plane's), and per pixel of them (band, W): texture coordinates (column, row; float32, far outside the
    texture where the ray meets no ground), whether the ray meets the ground, whether it is sky, the haze
    fraction, and the ego z of the unit ray (``up``, for the sky's gradient)."""

    band: int
    map_col: np.ndarray
    map_row: np.ndarray
    hit: np.ndarray
    sky: np.ndarray
    fog: np.ndarray
    up: np.ndarray


# ----------------------------------------------------------------------------- the world


@dataclass
class SyntheticWorld:
    """Renders frames of one site at a given size.

    Args:
        site: a bundled site name (``SITES``) or a :class:`Site`.
        image_size: ``(width, height)`` pixels of the rendered images.
        seed: traffic seed; frames are deterministic in (site, seed, time).
        camera: camera name written into the samples.
        appearance: light and weather (:class:`Appearance`); None or the default: the plain renderer's images,
            byte for byte.
        ground_cast: how a sloped site's pixels find the surface (:class:`reco.data.ground.GroundCast`); flat
            sites never use it (the plane's homography, as always).
    """

    site: Site | str = "intersection-a"
    image_size: tuple[int, int] = (480, 272)
    seed: int = 0
    camera: str = "cam0"
    appearance: Appearance | None = None
    ground_cast: GroundCast = field(default_factory=GroundCast)
    _noise: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if isinstance(self.site, str):
            self.site = bundled_site(self.site)
        site = self.site
        if site.ground is not None and hides_ground(site.ground, site.height_m, site.road_offset_m,
                                                    site.road_half_width_m):
            raise ValueError(f"site {site.name!r}: its ground profile hides ground behind a crest from the camera; "
                             "the renderer draws the ground before the boxes and could not hide those behind it "
                             "(use gentler grades, or a crest nearer the camera)")
        width, height = self.image_size
        if width < 16 or height < 16:
            raise ValueError(f"image_size {self.image_size} is too small (at least 16x16)")
        self.image_size = (int(width), int(height))
        self.K = intrinsics_for(self.site, self.image_size)
        self.T_nominal = _nominal_T(self.site)
        noise_rng = np.random.default_rng(self.seed + 7919)
        self._noise = noise_rng.normal(0, 3.0, (height + 64, width + 64, 1)).astype(np.float32)

    # ------------------------------------------------------------------ public

    def render(self, time_s: float = 0.0, offset_true: np.ndarray | None = None, sample_id: str = "") -> Sample:
        """The frame at ``time_s`` seen from the nominal pose moved by ``offset_true`` (radians / metres)."""
        offset = np.zeros(6) if offset_true is None else np.asarray(offset_true, np.float64).reshape(6)
        if not np.all(np.isfinite(offset)):
            raise ValueError(f"offset_true must be finite, got {offset}")
        T_true = geometry.apply_offset(torch.from_numpy(self.T_nominal), torch.from_numpy(offset)).numpy()
        cam = _Camera(self.K, T_true)
        objects = _traffic(self.site, self.seed, time_s)
        id_buffer = np.zeros((self.image_size[1], self.image_size[0]), np.int32)
        view = None if self.site.ground is None else self._surface_view(cam)
        if self.appearance is None or self.appearance.is_default:
            image = self._render_background(cam) if view is None else self._render_surface(cam, view)
            self._draw_cuboids(image, id_buffer, cam, objects, time_s)
            self._add_sensor_noise(image, time_s)
        else:
            image = self._render_lit(cam, objects, id_buffer, time_s, self.appearance, view)
        annotations = self._annotate(cam, objects, id_buffer)
        return Sample(
            image=image,
            K=self.K.copy(),
            T_nominal=self.T_nominal.copy(),
            offset_true=offset,
            timestamp_s=float(time_s),
            camera=self.camera,
            sample_id=sample_id or f"{self.site.name}/{self.seed}/{time_s:.3f}",
            **annotations,
        )

    def frames(self, fps: float, duration_s: float) -> Iterator[Sample]:
        """Unperturbed frames at ``fps`` over ``duration_s``."""
        for i in range(int(round(duration_s * fps))):
            yield self.render(i / fps)

    # ------------------------------------------------------------------ background

    def _render_background(self, cam: _Camera) -> np.ndarray:
        width, height = self.image_size
        tex = _ground_texture(self.site)
        ground_to_img = cam.K @ np.stack([cam.R[:, 0], cam.R[:, 1], cam.t], axis=1)
        H = ground_to_img @ tex.ground_from_texture()
        haze = np.array([178, 186, 196], np.float32) * self.site.brightness
        ground = cv2.warpPerspective(tex.image, H, (width, height), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=tuple(float(v) for v in haze * 0.8))
        # Per-pixel ray: the ego z component of the (unnormalised) ray K^-1 [u, v, 1] is linear in (u, v);
        # it tells which pixels see the sky and how far away the ground is (for haze).
        k_inv = np.linalg.inv(cam.K)
        a, b, c = cam.R.T[2] @ k_inv
        u = (np.arange(width, dtype=np.float32) + 0.5) * np.float32(a)
        v = (np.arange(height, dtype=np.float32) + 0.5) * np.float32(b) + np.float32(c)
        dz = v[:, None] + u[None, :]
        ray_norm = np.float32(np.linalg.norm(k_inv @ np.array([width / 2, height / 2, 1.0])))
        sky = dz >= -1e-4
        distance = np.float32(cam.center[2]) * ray_norm / np.maximum(-dz, np.float32(1e-4))
        fog = 1.0 - np.exp(-distance / np.float32(450.0))
        img = ground.astype(np.float32)
        img += fog[..., None] * (haze - img)
        if sky.any():
            elevation = np.clip(dz / ray_norm * 4.0, 0, 1)[..., None]
            zenith = np.array([95, 140, 205], np.float32) * self.site.brightness
            img = np.where(sky[..., None], haze + (zenith - haze) * elevation, img)
        return np.clip(img, 0, 255).astype(np.uint8)

    def _surface_view(self, cam: _Camera) -> "_SurfaceView":
        """Where the pixels' rays meet the site's sloped ground (:func:`reco.data.ground.cast_rays_to_ground`).

        Image rows whose every pixel sees the flat zone (the rows below the image of the line x = break: along a
        row the plane's hit is a monotone function of u, so the row's two ends decide) are the plane's, rendered
        by its homography; the rows above them (the band) are cast. Rays go through pixel coordinates (u, v) as
        ``cv2.warpPerspective`` samples them, so a ground point projects through ``K @ T`` onto the pixel that
        shows it. In the band every ``coarse_px``-th pixel (and its last row and column) marches; the others
        start from their coarse cell's bilinear inverse depth (affine in the pixel on a plane) and are polished,
        marching where that fails; a pixel whose cell's four corners all miss the ground is a miss (sky, or
        ground beyond the march's range).
        """
        width, height = self.image_size
        site, cast = self.site, self.ground_cast
        to_ego = cam.R.T @ np.linalg.inv(cam.K)
        flat_x = site.ground.break_m

        def height_fn(x, y):
            return site_ground_height_m(site, x, y)

        def rays_of(us: np.ndarray, vs: np.ndarray) -> np.ndarray:  # (len(vs) * len(us), 3), row-major
            uu, vv = np.meshgrid(us, vs)
            return np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], axis=1) @ to_ego.T

        ends = rays_of(np.array([0.0, width - 1.0]), np.arange(height, dtype=np.float64)).reshape(height, 2, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_flat = cam.center[0] - cam.center[2] / ends[..., 2] * ends[..., 0]
        row_flat = ((ends[..., 2] < 0) & (x_flat <= flat_x)).all(axis=1) & (cam.center[0] <= flat_x)
        not_flat = np.nonzero(~row_flat)[0]
        band = int(not_flat[-1]) + 1 if len(not_flat) else 0
        if band == 0:
            empty = np.zeros((0, width), np.float32)
            return _SurfaceView(0, empty, empty, empty.astype(bool), empty.astype(bool), empty, empty)
        step = cast.coarse_px
        uc = np.unique(np.r_[np.arange(0, width, step), width - 1]).astype(np.float64)
        vc = np.unique(np.r_[np.arange(0, band, step), band - 1]).astype(np.float64)
        t_c, hit_c = cast_rays_to_ground(cam.center, rays_of(uc, vc), height_fn, flat_x, cast)
        inv_c = np.where(hit_c, 1.0 / np.where(hit_c, t_c, 1.0), np.nan).reshape(len(vc), len(uc))
        iu, wu = _cells(uc, width)
        iv, wv = _cells(vc, band)
        corners = [inv_c[np.ix_(iv + dv, iu + du)] for dv in (0, 1) for du in (0, 1)]
        inv = ((1 - wv)[:, None] * ((1 - wu) * corners[0] + wu * corners[1])
               + wv[:, None] * ((1 - wu) * corners[2] + wu * corners[3]))
        all_miss = np.logical_and.reduce([np.isnan(c) for c in corners]).ravel()
        rays = rays_of(np.arange(width, dtype=np.float64), np.arange(band, dtype=np.float64))
        t = np.full(len(rays), np.nan)
        cast_rows = np.nonzero(~all_miss)[0]
        with np.errstate(divide="ignore"):
            guess = 1.0 / inv.ravel()[cast_rows]
        t[cast_rows], _ = cast_rays_to_ground(cam.center, rays[cast_rows], height_fn, flat_x, cast, t_guess=guess)
        hit = np.isfinite(t)
        t_hit = np.where(hit, t, 0.0)
        tex = _ground_texture(site)
        c = tex.cell_m
        far = -1.0e4  # outside the texture: its border colour, as the plane's warp gives beyond it
        map_col = np.where(hit, (tex.y_left_m - 0.5 * c - (cam.center[1] + t_hit * rays[:, 1])) / c, far)
        map_row = np.where(hit, (tex.x_far_m - 0.5 * c - (cam.center[0] + t_hit * rays[:, 0])) / c, far)
        # Haze and sky as the plane's renderer computes them: rays scaled to camera z = 1, the distance t times
        # the centre ray's length, the sky gradient by the ray's ego z over that length.
        ray_norm = float(np.linalg.norm(np.linalg.inv(cam.K) @ np.array([width / 2, height / 2, 1.0])))
        down = rays[:, 2] < -1e-4
        distance = np.where(hit, t_hit * ray_norm, cast.max_range_m)
        fog = 1.0 - np.exp(-distance / 450.0)
        shape = (band, width)
        return _SurfaceView(band, map_col.astype(np.float32).reshape(shape), map_row.astype(np.float32).reshape(shape),
                            hit.reshape(shape), (~hit & ~down).reshape(shape), fog.astype(np.float32).reshape(shape),
                            (rays[:, 2] / ray_norm).astype(np.float32).reshape(shape))

    def _render_surface(self, cam: _Camera, view: "_SurfaceView") -> np.ndarray:
        """The sloped counterpart of :meth:`_render_background`: below the band, the plane's render; in it, the
        texture at each pixel's surface point, the distance haze, and the sky where a ray meets no ground (above
        the horizon, unless rising ground stands there)."""
        img = self._render_background(cam)
        if view.band == 0:
            return img
        tex = _ground_texture(self.site)
        haze = np.array([178, 186, 196], np.float32) * self.site.brightness
        ground = cv2.remap(tex.image, view.map_col, view.map_row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                           borderValue=tuple(float(v) for v in haze * 0.8))
        top = ground.astype(np.float32)
        top += view.fog[..., None] * (haze - top)
        if view.sky.any():
            elevation = np.clip(view.up * 4.0, 0, 1)[..., None]
            zenith = np.array([95, 140, 205], np.float32) * self.site.brightness
            top = np.where(view.sky[..., None], haze + (zenith - haze) * elevation, top)
        img[:view.band] = np.clip(top, 0, 255).astype(np.uint8)
        return img

    # ------------------------------------------------------------------ cuboids

    def _sun(self) -> np.ndarray:
        """Unit ego vector towards the sun: the appearance's angles where it sets them, else the site's."""
        a = self.appearance
        az_deg = a.sun_azimuth_deg if a is not None and a.sun_azimuth_deg is not None else self.site.sun_azimuth_deg
        el_deg = (a.sun_elevation_deg if a is not None and a.sun_elevation_deg is not None
                  else self.site.sun_elevation_deg)
        az, el = math.radians(az_deg), math.radians(el_deg)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])

    def _vehicle_cuboids(self, objects) -> list[_Cuboid]:
        cuboids = []
        for index, (agent, centre, yaw) in enumerate(objects):
            w, l, h = agent.size_wlh
            if agent.kind in ("car", "van"):
                # Body and cabin: the silhouette a detector sees, inside the annotated box.
                body_h = h * 0.55
                base = 0.0 if self.site.ground is None else centre[2] - h / 2  # the ground under the centre
                cuboids.append(_Cuboid(np.array([centre[0], centre[1], base + body_h / 2]), (w, l, body_h), yaw,
                                       agent.color, index))
                cabin_l = l * (0.55 if agent.kind == "car" else 0.8)
                shift = -0.08 * l
                cab_centre = np.array([centre[0] + shift * math.cos(yaw), centre[1] + shift * math.sin(yaw),
                                       base + body_h + (h - body_h) / 2])
                glass = tuple(0.55 * c + 20 for c in agent.color)
                cuboids.append(_Cuboid(cab_centre, (w * 0.92, cabin_l, h - body_h), yaw, glass, index))
            else:
                cuboids.append(_Cuboid(centre, agent.size_wlh, yaw, agent.color, index))
        return cuboids

    def _draw_cuboids(self, image, id_buffer, cam: _Camera, objects, time_s: float, cuboids=None) -> None:
        """Painter's algorithm over all visible faces (far to near), vectorised up to the fill calls."""
        if cuboids is None:
            cuboids = list(_structures(self.site)) + self._vehicle_cuboids(objects)
        if not cuboids:
            return
        corners = np.stack([c.corners for c in cuboids])  # (N, 8, 3)
        quads = corners[:, np.array(_FACES)]  # (N, 5, 4, 3)
        face_centres = quads.mean(axis=2)
        centres = np.stack([c.center for c in cuboids])[:, None, :]
        normals = face_centres - centres
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True) + 1e-12
        to_camera = cam.center - face_centres
        visible = (normals * to_camera).sum(-1) > 0  # back-face culling
        distance = np.linalg.norm(to_camera, axis=-1)
        shade = 0.45 + 0.6 * np.clip(normals @ self._sun(), 0, None)  # (N, 5)
        colors = np.array([c.color for c in cuboids])[:, None, :] * shade[..., None]
        quads_cam = cam.to_cam(quads.reshape(-1, 3)).reshape(quads.shape)
        cuboid_idx, face_idx = np.nonzero(visible)
        order = np.argsort(-distance[cuboid_idx, face_idx], kind="stable")
        for k in order:
            i, j = cuboid_idx[k], face_idx[k]
            poly_cam = quads_cam[i, j]
            if (poly_cam[:, 2] < 0.2).any():
                poly_cam = _clip_near(poly_cam)
                if len(poly_cam) < 3:
                    continue
            pix = cam.pix(poly_cam)
            color = tuple(float(min(255.0, ch)) for ch in colors[i, j])
            _fill(image, pix, color, antialias=True)
            _fill(id_buffer, pix, cuboids[i].object_index + 1)
            if cuboids[i].windows and j != 0:
                self._draw_windows(image, cam, quads[i, j], color)

    def _draw_windows(self, image, cam: _Camera, quad: np.ndarray, wall_color) -> None:
        """A grid of dark windows on a vertical building face (strong straight-line cues), in one fill call."""
        bottom_a, bottom_b, top_b = quad[0], quad[1], quad[2]
        along, up = bottom_b - bottom_a, top_b - bottom_b
        width_m, height_m = np.linalg.norm(along), np.linalg.norm(up)
        if width_m < 3 or height_m < 3 or np.linalg.norm(quad.mean(0) - cam.center) > 140:
            return
        along_u, up_u = along / width_m, up / height_m
        floors = np.arange(1.0, height_m - 1.5, 3.2)
        cols = np.arange(1.0, width_m - 1.5, 2.6)
        origins = bottom_a + cols[None, :, None] * along_u + floors[:, None, None] * up_u  # (F, C, 3)
        offsets = np.stack([np.zeros(3), along_u * 1.4, along_u * 1.4 + up_u * 1.6, up_u * 1.6])  # (4, 3)
        windows = (origins.reshape(-1, 1, 3) + offsets[None]).reshape(-1, 3)
        windows_cam = cam.to_cam(windows).reshape(-1, 4, 3)
        in_front = (windows_cam[..., 2] > 0.2).all(axis=1)  # windows crossing the near plane are dropped
        if not in_front.any():
            return
        pix = cam.pix(windows_cam[in_front].reshape(-1, 3)).reshape(-1, 4, 2)
        _fill_polygons(image, _fixed_point(pix), tuple(0.35 * c for c in wall_color))

    def _noise_at(self, time_s: float) -> np.ndarray:
        height, width = self.image_size[1], self.image_size[0]
        shift = int(time_s * 997) % 64
        return self._noise[shift:shift + height, (shift * 7) % 64:(shift * 7) % 64 + width]

    def _add_sensor_noise(self, image: np.ndarray, time_s: float) -> None:
        noise = self._noise_at(time_s)
        out = image.astype(np.int16) + noise.astype(np.int16)
        np.clip(out, 0, 255, out=out)
        image[:] = out.astype(np.uint8)

    # ------------------------------------------------------------------ appearance

    def _render_lit(self, cam: _Camera, objects, id_buffer: np.ndarray, time_s: float, a: Appearance,
                    view: "_SurfaceView | None" = None) -> np.ndarray:
        """The frame under appearance ``a``: today's ground and sky as the day's radiance, then cast shadows, a wet
        road, dusk's sky and headlight beams on the ground, the cuboids, the exposure (brightness, white balance,
        dusk's low light), the lamps themselves, and the sensor's noise and clipping."""
        img = (self._render_background(cam) if view is None else self._render_surface(cam, view)).astype(np.float32)
        rays = _RayGeometry(cam, self.image_size)
        if view is not None and view.band:  # rising ground can stand above the horizon; haze by the surface's distance
            rays.sky, rays.fog = rays.sky.copy(), rays.fog.copy()
            rays.sky[:view.band], rays.fog[:view.band] = view.sky, view.fog
        cuboids = list(_structures(self.site)) + self._vehicle_cuboids(objects)
        if a.casts_shadows:
            self._cast_shadows(img, cam, cuboids, a)
        if a.wet:
            self._wet_ground(img, cam, rays, objects, time_s, cuboids, view)
        light = _DUSK_LIGHT if a.dusk else 1.0
        if a.dusk:
            img[rays.sky] = self._dusk_sky(rays) / light  # the gain below brings it to the dusk colour
            self._headlight_beams(img, cam, objects)
        self._draw_cuboids(img, id_buffer, cam, objects, time_s, cuboids)
        gain = (a.brightness * light) * a.white_balance()
        cv2.multiply(img, (float(gain[0]), float(gain[1]), float(gain[2]), 0.0), dst=img)
        if a.dusk:
            self._draw_lamps(img, id_buffer, cam, objects)
        noise = self._noise_at(time_s)
        img += noise * np.float32(_DUSK_NOISE_GAIN) if a.dusk else noise
        np.clip(img, 0.0, 255.0, out=img)
        img += 0.5
        return img.astype(np.uint8)

    def _cast_shadows(self, img: np.ndarray, cam: _Camera, cuboids, a: Appearance) -> None:
        """Darken the ground where a box's shadow falls: its 8 corners projected along the sun onto z = 0, hulled."""
        if not cuboids:
            return
        sun = self._sun()
        sun_z = max(float(sun[2]), math.sin(math.radians(2.0)))  # a sun on the horizon: long, not infinite, shadows
        corners = np.stack([c.corners for c in cuboids])  # (N, 8, 3)
        if self.site.ground is None:
            ground = corners[..., :2] - (np.clip(corners[..., 2:3], 0.0, None) / sun_z) * sun[:2]
        else:  # cast from each box's base (the ground under it) and laid on the surface at the hull's corners
            base = corners[..., 2:3].min(axis=1, keepdims=True)
            ground = corners[..., :2] - (np.clip(corners[..., 2:3] - base, 0.0, None) / sun_z) * sun[:2]
        height, width = img.shape[:2]
        mask = np.zeros((height, width), np.uint8)
        for hull_src in ground.astype(np.float32):
            self._fill_on_ground(mask, cam, cv2.convexHull(hull_src)[:, 0, :].astype(np.float64))
        if not mask.any():
            return
        elevation_deg = math.degrees(math.asin(min(1.0, max(0.0, float(sun[2])))))
        depth = _SHADOW_DEPTH * min(1.0, elevation_deg / 10.0) * (0.4 if a.dusk else 1.0)
        mask = cv2.blur(mask, (3, 3))  # a penumbra of about a pixel
        factor = 1.0 - np.float32(depth / 255.0) * mask.astype(np.float32)
        img *= factor[..., None]

    def _wet_ground(self, img: np.ndarray, cam: _Camera, rays: "_RayGeometry", objects, time_s: float,
                    cuboids, view: "_SurfaceView | None" = None) -> None:
        """A wet road: the ground darker and more saturated, mirroring (Fresnel) a render of the world seen from
        the camera mirrored in z = 0, smeared vertically (a rippled film of water makes streaks). On sloped ground
        the wetness follows the surface (``view``); the mirror and the Fresnel angle stay those of z = 0 (the
        grades are a few percent: the reflection is smeared anyway)."""
        width, height = self.image_size
        tex = _ground_texture(self.site)
        H = cam.K @ np.stack([cam.R[:, 0], cam.R[:, 1], cam.t], axis=1) @ tex.ground_from_texture()
        road = cv2.warpPerspective(tex.road, H, (width, height), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float32) / 255.0
        if view is not None and view.band:  # above the flat zone: the asphalt where each ray meets the surface
            road[:view.band] = cv2.remap(tex.road, view.map_col, view.map_row, cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float32) / 255.0
        wetness = (0.35 + 0.65 * road) * (~rays.sky)  # asphalt holds a film of water; sidewalks, verges less
        # The mirrored world: sky along the reflected ray (same gradient and haze as the sky), then the cuboids; at
        # half the size from 960 pixels wide (it is smeared anyway), then scaled up.
        scale = 2 if width >= 960 else 1
        K_m = cam.K.copy()
        K_m[:2] /= scale
        size_m = (width // scale, height // scale)
        rays_m = rays if scale == 1 else _RayGeometry(_Camera(K_m, cam.T), size_m)
        haze = np.array([178, 186, 196], np.float32) * self.site.brightness
        zenith = np.array([95, 140, 205], np.float32) * self.site.brightness
        elevation = np.clip(-rays_m.dz / rays_m.ray_norm * 4.0, 0, 1)[..., None]
        mirror = haze + (zenith - haze) * elevation
        flip = np.diag([1.0, 1.0, -1.0])
        T_mirror = cam.T.copy()
        T_mirror[:3, :3] = cam.R @ flip  # X_cam = R (M X) + t: the image of the mirrored world
        self._draw_cuboids(mirror, np.zeros((size_m[1], size_m[0]), np.int32), _Camera(K_m, T_mirror), objects,
                           time_s, cuboids)
        mirror += rays_m.fog[..., None] * (haze - mirror)
        mirror = cv2.blur(mirror, (3, max(3, size_m[1] // 30)))
        if scale != 1:
            mirror = cv2.resize(mirror, (width, height), interpolation=cv2.INTER_LINEAR)
        t = 1.0 - np.clip(-rays.dz / rays.length, 0.0, 1.0)
        fresnel = t * t
        fresnel *= fresnel
        fresnel *= t
        k = (_WATER_F0 + (1.0 - _WATER_F0) * fresnel) * wetness  # reflectance (0 on the sky: nothing changes)
        # wet = (grey + (img - grey) * sat) * dark, sat = 1 + 0.35 w, dark = 1 - 0.45 w (darker, more saturated);
        # out = wet (1 - k) + k mirror, as per-pixel gains on img, an offset and the mirror.
        grey = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        sat = 1.0 + 0.35 * wetness
        keep = (1.0 - 0.45 * wetness) * (1.0 - k)
        img *= (sat * keep)[..., None]
        img += ((1.0 - sat) * keep * grey)[..., None]
        img += mirror * k[..., None]

    def _dusk_sky(self, rays: "_RayGeometry") -> np.ndarray:
        """(n, 3) dusk colours of the sky pixels (in ``rays.sky`` order)."""
        elevation = np.clip(rays.dz[rays.sky] / rays.ray_norm * 4.0, 0, 1)[:, None]
        return _DUSK_SKY_HORIZON + (_DUSK_SKY_ZENITH - _DUSK_SKY_HORIZON) * elevation

    def _vehicle_lamps(self, objects):
        """Per vehicle with lamps: (index, kind, centre, heading unit (2,), lateral unit (2,), w, l)."""
        for index, (agent, centre, yaw) in enumerate(objects):
            if agent.kind in ("pedestrian",):
                continue
            w, l, _ = agent.size_wlh
            fwd = np.array([math.cos(yaw), math.sin(yaw)])
            yield index, agent.kind, centre, fwd, np.array([-fwd[1], fwd[0]]), w, l

    def _fill_on_ground(self, mask: np.ndarray, cam: _Camera, xy_m: np.ndarray) -> None:
        """Fill ``mask`` with 255 inside the polygon ``xy_m`` (K, 2) ego metres laid on the site's ground (z = 0 on
        a flat site), clipped at the near plane (nothing when less than a triangle is left in front)."""
        z = (np.zeros((len(xy_m), 1)) if self.site.ground is None
             else site_ground_height_m(self.site, xy_m[:, 0], xy_m[:, 1])[:, None])
        poly = cam.to_cam(np.concatenate([xy_m, z], axis=1))
        if (poly[:, 2] < 0.2).any():
            poly = _clip_near(poly)
            if len(poly) < 3:
                return
        _fill(mask, cam.pix(poly), 255)

    def _headlight_beams(self, img: np.ndarray, cam: _Camera, objects) -> None:
        """Headlight light on the road ahead of each vehicle: a trapezoid from the bumper to 14 m ahead."""
        height, width = img.shape[:2]
        mask = np.zeros((height, width), np.uint8)
        for _, kind, centre, fwd, lat, w, l in self._vehicle_lamps(objects):
            front = centre[:2] + fwd * (l / 2)
            reach, spread = (8.0, 0.8) if kind == "cyclist" else (14.0, 1.6)
            quad = np.array([front + lat * w / 2, front - lat * w / 2,
                             front + fwd * reach - lat * (w / 2 + spread), front + fwd * reach + lat * (w / 2 + spread)])
            self._fill_on_ground(mask, cam, quad)
        if mask.any():
            mask = cv2.blur(mask, (max(3, width // 120), max(3, width // 120)))
            img *= (1.0 + np.float32(2.5 / 255.0) * mask.astype(np.float32))[..., None]

    def _draw_lamps(self, img: np.ndarray, id_buffer: np.ndarray, cam: _Camera, objects) -> None:
        """Headlights (white) on visible front faces and taillights (red) on visible backs: a saturated core with
        a glow, where the vehicle itself is what the pixel shows (nothing nearer hides the lamp)."""
        height, width = img.shape[:2]
        f = float(cam.K[0, 0])
        for index, kind, centre, fwd, lat, w, l in self._vehicle_lamps(objects):
            z = 0.9 if kind == "cyclist" else (0.85 if kind in ("truck", "bus") else 0.65)
            if self.site.ground is not None:
                z += centre[2] - objects[index][0].size_wlh[2] / 2  # the ground under the vehicle
            insets = (0.0,) if kind == "cyclist" else (w / 2 - 0.3, -(w / 2 - 0.3))
            for sign, color in ((1.0, (255.0, 248.0, 230.0)), (-1.0, (230.0, 25.0, 20.0))):
                face = centre[:2] + sign * fwd * (l / 2 + 0.02)
                if float(sign * fwd @ (cam.center[:2] - face)) <= 0:
                    continue  # that face looks away from the camera
                for inset in insets:
                    p = np.array([*(face + lat * inset), z])
                    pc = cam.to_cam(p[None])[0]
                    if pc[2] < 0.5:
                        continue
                    u, v = cam.pix(pc[None])[0]
                    iu, iv = int(u), int(v)
                    if not (0 <= iu < width and 0 <= iv < height) or id_buffer[iv, iu] != index + 1:
                        continue
                    radius = max(0.8, f * (0.12 if sign > 0 else 0.08) / pc[2])
                    _glow(img, u, v, radius, color)

    # ------------------------------------------------------------------ annotations

    def _annotate(self, cam: _Camera, objects, id_buffer: np.ndarray) -> dict:
        width, height = self.image_size
        counts = np.bincount(id_buffer.ravel(), minlength=len(objects) + 1)
        boxes_3d, classes, boxes_2d, trunc, occl = [], [], [], [], []
        image_rect = np.array([[0, 0], [width, 0], [width, height], [0, height]], np.float32)
        for index, (agent, centre, yaw) in enumerate(objects):
            w, l, h = agent.size_wlh
            corners = box_corners(np.array([[*centre, w, h, l, yaw]]))[0]
            corners_cam = cam.to_cam(corners)
            if (corners_cam[:, 2] <= 0.5).any():
                continue  # partly behind the camera: not annotated, as in the data sets
            pix = cam.pix(corners_cam)
            x_min, y_min = pix.min(0)
            x_max, y_max = pix.max(0)
            full_area = (x_max - x_min) * (y_max - y_min)
            cx_min, cy_min = max(x_min, 0.0), max(y_min, 0.0)
            cx_max, cy_max = min(x_max, float(width)), min(y_max, float(height))
            if cx_max - cx_min < 1 or cy_max - cy_min < 1:
                continue  # outside the image
            inside_area = (cx_max - cx_min) * (cy_max - cy_min)
            truncation = 1.0 - inside_area / max(full_area, 1e-9)
            hull = cv2.convexHull(pix.astype(np.float32))
            area_in_image, _ = cv2.intersectConvexConvex(hull, image_rect)
            visible = counts[index + 1]
            if area_in_image < 1.0 or visible == 0:
                continue  # fully hidden
            visible_fraction = min(1.0, visible / area_in_image)
            occluded = 1.0 - visible_fraction
            level = 0 if occluded < 0.1 else (1 if occluded <= 0.5 else 2)
            w, l, h = agent.size_wlh
            boxes_3d.append([centre[0], centre[1], centre[2], w, h, l, yaw])
            classes.append(_CLASS_SPECS[agent.kind][0])
            boxes_2d.append([cx_min, cy_min, cx_max, cy_max])
            trunc.append(truncation)
            occl.append(level)
        return {
            "boxes_3d": np.array(boxes_3d, np.float64).reshape(-1, 7),
            "classes": np.array(classes, dtype=object),
            "boxes_2d": np.array(boxes_2d, np.float64).reshape(-1, 4),
            "truncation": np.array(trunc, np.float64),
            "occlusion": np.array(occl, np.int64),
        }
