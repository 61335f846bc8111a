"""Classical reference-image estimator of a static camera's pose offset (OpenCV only, no learning).

A static roadside camera that rotates about its optical centre moves every scene point by the homography
``K R K^-1``, whatever its depth; the ground plane moves by a plane-induced homography that also sees changes
of height and position. :class:`HomographyEstimator` keeps features of a reference frame (taken at the
reference pose, usually the calibration) on static structure only - moving objects' 2D boxes (padded) and the
sky above the horizon are masked - and for a new frame

1. matches features (SIFT where this OpenCV build has it, ORB otherwise) with a ratio test;
2. keeps the matches consistent with one homography (RANSAC); under a pure rotation that is every static
   point, under a translation it is the ground plane; reference corners are then tracked into the frame
   (pyramidal Lucas-Kanade) from where that homography and, once there is one, the last frame's explanation
   put them, each keeping the track with the smaller forward-backward error. The next frames are tracked
   from the last explanation alone, at full resolution, without descriptors: each corner at its ground
   depth, so that after a height or sideways step the near ground, which moves much more than the far
   structure and alone tells a translation from a rotation, is still tracked (one homography seeds one plane);
3. seeds the rotation from that homography projected to the nearest rotation (``K^-1 H K``);
4. refines all six offsets jointly by robust (Huber) Gauss-Newton on the reprojection error of a
   point model: each reference feature is a ray from the reference optical centre with the inverse depth of
   its ground intersection under the reference pose (z = 0), or inverse depth 0 (a point at infinity) where
   the ray is above the horizon or meets the ground beyond ``far_range_m``. Rotation alone moves every
   feature by ``K R K^-1`` independently of that depth, so building faces (whose ground depth is wrong) are
   exact for rotations; height and position changes are measured by the parallax of ground features.
   A feature put at infinity is not known to be there (a building face 80 m away moves about a pixel under a
   0.15 m height change, and held at infinity it reads that as pitch): with ``far_depth_joint`` its inverse
   depth (>= 0, under a weak prior towards 0) is solved with the offset in every fit (Schur complement), so
   it constrains the offset only across the direction its depth moves it. A feature whose ray meets the
   ground beyond ``far_ground_joint_m`` is not known to lie there either (a wall's ray below the horizon
   meets the ground behind the wall): its inverse depth is solved the same way, at least the ground's;
   Three hypotheses of the same images are refined and judged by the same score (:meth:`_support`): the
   rotation seed; the **near ground** alone with the rotation held first (a height change moves near ground
   points much more than far ones, a pitch change moves all by the same angle: the near ground carries the
   translation, and the off-ground structure, whose depth the reference cannot know, must not be read at
   infinity and turn a height step into pitch); and the **explanation held** on the last frame, which another
   replaces only when it explains ``switch_margin`` more of the features (a re-seed does not flip it); it is
   refined on the features it explains itself, not on the homography's inliers, on which it could only
   converge to the seed's explanation. A line search between the two best supported refines along the
   direction the images confuse, and a pair search moves rotation and translation together.
   On a frame tracked from the previous one (``hold_on_tracks``) the held explanation is refined first,
   alone, under a prior towards itself (the camera does not move between frames without evidence); it is
   kept while it explains ``hold_keep_share`` of the share of tracks it explained when the full search chose
   it, and the searches above run only when it does not (a step, a shake, a re-seed), judging it beside the
   others and moving it by small pair-search steps only (the tracks agree with it, so the camera has not
   jumped). Calm frames then cost one refinement, not five, and their estimates do not hop between
   explanations the images barely tell apart.
   After a sideways or height step the near ground moves 20-45 px from where the held explanation seeds its
   tracks, and LK on road texture does not follow that, not even over a pyramid; the far structure, which a
   rotation explains, keeps its tracks, so the fit would slide to a rotation and hold it. Where the near-ground
   tracks agreeing with the held explanation fall below ``reacquire_drop`` of their recent count
   (``reacquire_ground``), candidate offsets along the confused pairs (height with pitch, sideways with yaw,
   forward with roll; the rotation keeping the far structure) are scored by how many near-ground corners LK
   finds where each puts them, from the reference warped onto the frame by the candidate's ground plane; the
   best one's near-ground tracks join the frame's and it is judged beside the other hypotheses.
   Features of unknown depth (far structure, walls, poles that the reference puts on the ground behind them)
   cannot tell a sideways move from a yaw, and after a step in heavy traffic they can be most of what is
   matched. The road near the camera can: with ``ground_check`` the reference's static ground nearer than
   ``ground_check_range_m`` is sampled (band-passed grey values at its ground depth), and where the
   hypotheses disagree the one that lays those samples best onto the frame wins (zero-mean normalised
   correlation); a frame whose explanation departs from the held one must align them better than the held
   one does, over the whole ground and on each side (left, right) of its nearer half that both see, or it
   fails (``unsupported_switch``) and the held explanation stays. A side that neither explanation aligns to
   ``ground_check_min_alignment``, or whose texture looks the same under both (lane lines along a forward
   move: ``_sides_blind``), neither supports nor refuses; where every side seen is blind, the whole decides.
   A near ground that neither explanation aligns (covered by a vehicle that no box masks) supports no switch,
   nor one that the new explanation does not align to at least ``ground_check_min_alignment`` (correlations
   near zero are noise).
   The same samples then place the explanation along the pitch / height ridge (``ground_ridge``): the
   features leave that direction loosely held where much of what they see is of unknown depth, and a calm
   camera's fits slide along it, to one side; the height is moved (with the pitch that keeps the far
   structure in place) to where the near ground aligns best, where that is better on both sides.
5. reports a 1-sigma per axis from the residual-scaled Gauss-Newton covariance, and NaN for an axis whose
   sigma is beyond what the data can tell (translation along the ground is weakly observable for a camera
   looking far down the road: a weak prior keeps the solve well posed and the axis is reported
   unobservable rather than as a guess).

Frames, units and the offset are the project's conventions (``reco.geometry``): ego x forward, y left, z up,
ground z = 0; ``T`` ego -> camera (OpenCV); the offset ``[roll, pitch, yaw, tx, ty, tz]`` moves the camera about
its own optical centre with axes in the ego frame (``R_d = Rz(yaw) Ry(pitch) Rx(roll)``, ``C' = [[R_d C_R, c + t]]``);
yaw > 0 turns left, pitch > 0 tilts down, tz > 0 raises. The estimate is the camera's motion away from the
**reference** pose (the ``T_nominal`` given to :meth:`HomographyEstimator.set_reference`), shown in display
units (degrees, metres).

Degenerate frames (black or uniform image, heavy blur, too few features or inliers, a homography that
does not describe a rotation) are reported by ``status`` with the offset all NaN, never as zero offsets.
The library never prints, logs to stdout or exits.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from reco.geometry_np import offset_to_display, offset_to_rotation

__all__ = [
    "HomographyConfig",
    "HomographyEstimate",
    "HomographyEstimator",
    "STATUSES",
    "available_features",
]

#: Every status :meth:`HomographyEstimator.estimate` may report.
STATUSES: tuple[str, ...] = ("ok", "too_few_features", "too_few_inliers", "low_texture", "degenerate", "no_reference")

_DEG = 180.0 / math.pi
_PYRDOWN_SIGMA_PX = 1.1  # the Gaussian sigma of cv2.pyrDown's 5-tap kernel, input pixels


def available_features() -> tuple[str, ...]:
    """Feature types this OpenCV build offers to the estimator (``"orb"`` always; ``"sift"``, ``"akaze"`` if present)."""
    names = []
    if hasattr(cv2, "SIFT_create"):
        names.append("sift")
    if hasattr(cv2, "AKAZE_create"):
        names.append("akaze")
    names.append("orb")
    return tuple(names)


@dataclass
class HomographyConfig:
    """Thresholds of :class:`HomographyEstimator`. Pixel values are in pixels of the *input* image unless noted."""

    # --- features
    feature: str = "auto"  # "auto" (sift if this cv2 build has it, else orb) | "sift" | "akaze" | "orb"
    max_features: int = 2000  # keypoints kept per image (strongest first)
    max_image_side: int = 960  # images are downscaled (INTER_AREA) so the longer side is at most this, for speed
    ratio_test: float = 0.8  # Lowe's ratio: best / second-best descriptor distance must be below this
    sift_contrast: float = 0.02  # SIFT contrastThreshold (OpenCV default 0.04): more features on faint road texture
    # --- sub-pixel tracking (pyramidal Lucas-Kanade seeded by the descriptor homography)
    refine_lk: bool = True  # track reference corners into the frame for sub-pixel matches (same image size only)
    lk_corners: int = 1500  # Shi-Tomasi corners of the reference to track
    lk_corner_quality: float = 0.005  # goodFeaturesToTrack qualityLevel
    lk_min_distance_px: float = 4.0  # goodFeaturesToTrack minDistance, processing pixels
    lk_window_px: int = 15  # LK window side, processing pixels
    lk_levels: int = 2  # LK pyramid levels above the seed (the homography already brings tracks within a few px)
    lk_fb_max_px: float = 0.25  # forward-backward error allowed, processing pixels
    lk_iterations: int = 30  # LK iterations per corner and level, at most ...
    lk_epsilon_px: float = 0.01  # ... ending once a step moves the track less than this (processing pixels)
    aperture_weights: bool = False  # a corner's track residual weighed by its LK window's structure tensor in
    # the fits: a corner on an edge (a pole, a wall's side, a lane line) pins its track across the edge only, and
    # along it LK ends where noise and the edge's ends put it. Measured (reco_monitor/RESULTS.md, "Twelfth
    # stop"): it halves the per-frame error of yaw, tx and ty but splits boulevard-e's pitch steps into pitch
    # and height (the along-edge pixels of its walls' vertical edges, seeded by the held explanation, were
    # what held the pitch / height ridge), so it is off
    aperture_min_ratio: float = 0.01  # ... the weak direction's information relative to the strong one's, at least
    track_from_previous: bool = True  # after an ok frame, seed LK with its homography and skip the descriptors
    track_min_agreement: float = 0.95  # ... while the share of tracks within the RANSAC threshold of that
    # homography stays at least this fraction of what it was when the descriptors gave it (a height step moves
    # the near ground off it while far structure stays: gated by a stale homography the fit reads pitch)
    track_with_model: bool = True  # ... seeded where the last ok frame's 6-DoF explanation puts each corner (its
    # ground depth; infinity above the horizon) and gated by the share of tracks that stay within the RANSAC
    # threshold of that prediction: one homography seeds only one plane, and after a sideways or height step
    # it loses the near ground, which alone tells the translation from a rotation
    track_fallback: bool = True  # where the descriptors fail a frame, LK from the last ok homography is tried
    fallback_lk_levels: int = 2  # ... over this many pyramid levels (measured: 4 keeps fewer tracks than 2)
    fallback_seed_inliers: int = 10  # ... whose RANSAC homography, with at least this many inliers, only seeds
    # the fallback's own tracks: on a view with little texture the coarse levels follow the motion but keep a
    # third of the tracks; tracked again at full resolution from that homography (fallback_refine_levels) they
    # are as many as on a calm frame, and those must give min_inliers RANSAC inliers, as the descriptors must
    fallback_refine_levels: int = 0
    tracked_lk_levels: int = 0  # pyramid levels of the tracks seeded by the last explanation (track_with_model):
    # none, the seeds are within a pixel or two on a tracked frame, and a coarse level only lets a track jump to
    # another structure (a frame that moved more fails the gate and the descriptors re-seed)
    track_seed_deg: float = 0.2  # a frame found by the descriptors seeds tracking only if its offset is this close
    track_seed_m: float = 0.1  # ... (and this close in translation) to the previous ok frame's: one wrong
    # solution (a plane of unmasked traffic) then stays a lone outlier instead of being tracked for a second
    blur_sigma_px: float = 0.0  # Gaussian pre-blur of the processing image (aliased edges, sensor noise), processing px
    # --- masks
    sky_margin_deg: float = 1.0  # features whose ray points more than this above the horizon are dropped (sky, clouds)
    box_padding_px: float = 6.0  # moving objects' boxes are grown by this many pixels on every side ...
    box_padding_frac: float = 0.1  # ... plus this fraction of the box size (shadows, box error)
    # --- degeneracy gates
    min_texture: float = 2.0  # mean |Laplacian| (grey levels, processing scale) over the mask; below: "low_texture"
    min_sharpness_ratio: float = 0.25  # texture relative to the reference's; below: "low_texture" (blur, fog, night)
    min_features: int = 30  # keypoints on static structure; fewer: "too_few_features"
    min_matches: int = 20  # ratio-test matches; fewer: "too_few_inliers"
    min_inliers: int = 20  # inliers of the final 6-DoF fit; fewer: "too_few_inliers"
    min_inlier_fraction: float = 0.15  # inliers / matches; lower: "too_few_inliers" (mostly a different scene)
    min_spread_frac: float = 0.04  # inliers' pixel spread (std of u and of v) over the image side; less: "degenerate"
    # --- robust fitting
    ransac_threshold_px: float = 2.0  # RANSAC reprojection threshold of the homography, processing pixels
    ransac_confidence: float = 0.999  # RANSAC confidence
    ransac_max_iters: int = 2000  # RANSAC iterations at most
    inlier_threshold_px: float = 1.0  # residual (processing pixels) under the 6-DoF model to count as an inlier
    huber_px: float = 0.75  # Huber scale of the Gauss-Newton loss, processing pixels
    gn_iterations: int = 8  # Gauss-Newton (IRLS) iterations per round, at most ...
    gn_step_rad: float = 1e-5  # ... ending once a step moves every rotation less than this (5.7e-4 deg) ...
    gn_step_m: float = 1e-3  # ... and every translation less than this (1 mm; both a tenth or less of one
    # frame's noise: 1e-6 rad and 0.1 mm cost 15-30 % more of the estimator's CPU for the same levels)
    far_range_m: float = 250.0  # ground intersections farther than this are treated as points at infinity
    free_depth: bool = True  # features off the ground (building faces, poles) get their own depth when that fits
    free_depth_gain_px: float = 0.3  # ... only if it lowers their residual by this much (processing px)
    far_depth_joint: bool = True  # features taken to be at infinity (above the horizon, beyond far_range_m) get
    # their inverse depth (>= 0) solved with the offset in every fit, not after it: building faces at 80 m move
    # about a pixel under a 0.15 m height change, and a fit that holds them at infinity reads that as pitch
    far_depth_prior_m: float = 60.0  # ... under a zero-mean prior on that inverse depth of 1-sigma 1 / this (30
    # let a calm log on a sloped site flip between two explanations along the pitch / height ridge; 100 reads
    # height steps 10-30 % low)
    far_ground_joint_m: float = 60.0  # features whose reference ray meets the ground beyond this may stand on it
    # nearer (a building's wall below the horizon: its ray meets the ground behind it): their inverse depth is
    # solved with the offset as the far features' is, at least the ground's; held at the ground's depth, a wall
    # 80 m away that the ground puts at 150 m moves 2 px more under a 0.9 m sideways step than its depth says,
    # and the fit reads the step as yaw (0: off) ...
    far_ground_prior_m: float = 150.0  # ... under a prior of 1-sigma 1 / this about the ground's inverse depth
    # (1 / 60, the far features', doubles the per-frame scatter of a calm log whose near ground traffic hides;
    # 1 / 300 holds the walls back and reads the sideways step 7 % short)
    min_depth_m: float = 2.0  # a freed feature is at least this far from the camera
    rounds: int = 5  # rounds of (fit, depth update, inlier re-selection)
    max_rotation_deg: float = 15.0  # a seed rotation larger than this is "degenerate" (not a small offset)
    # --- hypotheses (the same images explained two ways: the better supported explanation wins)
    ground_hypothesis: bool = True  # also refine from the near ground alone (height / sideways changes)
    near_ground_m: float = 60.0  # ... the features whose reference ray meets the ground nearer than this
    hold_explanation: bool = True  # also refine from the last ok frame's offset, and keep it unless ...
    freed_support: float = 0.5  # a feature below the horizon explained only off the ground counts this much
    depth_weights: bool = True  # ... in the Gauss-Newton fits too, not only in the support that judges them
    switch_margin: float = 0.02  # ... another hypothesis explains this fraction more features
    # --- the near ground re-acquired (a sideways or height step moves it 20-45 px from where the held
    # explanation seeds its tracks; LK cannot follow that on road texture, even over a pyramid, while the far
    # structure keeps its tracks and lets the fit slide to a rotation)
    reacquire_ground: bool = True  # on a tracked frame whose near-ground tracks stop agreeing, search for them
    reacquire_drop: float = 0.5  # ... when those agreeing with the held explanation fall below this share of
    # their recent count (the median over the last reacquire_window_frames ok tracked frames: traffic that
    # covers the near ground swings the count, a step drops it at once) ...
    reacquire_min_near: int = 20  # ... that count being at least this (a camera that sees little near ground
    # has nothing to re-acquire)
    reacquire_window_frames: int = 30
    reacquire_steps_m: tuple[float, ...] = (0.15, 0.3, 0.45, 0.6, 0.8, 1.0, 1.25)  # candidate translations along
    # each confused pair (height with pitch, sideways with yaw, forward with roll), the rotation keeping the far
    # structure where the held explanation has it; each candidate's reference warped onto the frame by its
    # ground plane, and LK at full resolution from where it puts the near-ground corners
    reacquire_probe_corners: int = 80  # near-ground corners (strongest first) scoring each candidate
    reacquire_gain: float = 2.0  # the best candidate must bring this many times the held explanation's near-ground
    # agreement on those corners, and at least half of reacquire_min_near; its tracks then join the frame's and
    # the full search judges it beside the other hypotheses
    ground_check: bool = True  # a frame whose explanation departs from the held one (beyond track_seed_deg /
    # track_seed_m) must align the reference's near ground with the frame better than the held one does (overall
    # and on each side of the nearer half), or it fails ("unsupported_switch"): the matched features alone can
    # be a few poles, stopped vehicles (their ground depth is wrong) or the edge of a truck no box masks, while
    # the road that would say otherwise is not matched after a sideways step or is covered
    ground_check_range_m: float = 40.0  # ... the reference's static ground nearer than this, ...
    ground_check_step_px: int = 4  # ... sampled every this many processing pixels, ...
    ground_check_band_px: tuple[float, float] = (1.5, 5.0)  # ... band-passed (the difference of Gaussian blurs of
    # these sigmas, processing px: the road's markings and texture, not its shading nor its pixel noise, so
    # that a pixel of per-frame vibration does not decide) and compared by zero-mean normalised correlation
    # with the frame's at where each explanation puts the samples
    ground_check_min_samples: int = 300  # fewer samples visible under both: no check (too little road seen)
    ground_check_min_shift_px: float = 1.5  # explanations that put those samples less than this far apart (RMS,
    # processing px: about the band's finer blur) are not told apart by the ground: the features' support decides
    ground_check_max_samples: int = 6000  # more are thinned evenly (the cost is per sample and candidate)
    ground_check_blind_correlation: float = 0.9  # a side of the nearer ground whose reference texture, moved by
    # the pixels between two explanations, still correlates with itself this much cannot tell them apart (lane
    # lines along a forward move slide along themselves; textured road decorrelates within a few pixels): in a
    # switch's check it neither supports nor refuses (HomographyEstimator._sides_blind)
    ground_check_min_alignment: float = 0.5  # the ground is seen under an explanation where its alignment reaches
    # this (whole ground and each side it is judged on): a switch needs it under the new explanation, and a move
    # along the ridge (below) under the fit; under a truck that no box masks the correlations are 0.0-0.4, noise
    # that a judgement or a move must not follow
    ground_ridge: bool = True  # after the final fit, move the explanation along the pitch / height ridge (the
    # height changed, the pitch that keeps the far structure in place) to where the near ground samples align best,
    # if that aligns them better over the whole ground and on both sides of its nearer half: features of unknown
    # depth (far structure solved with the offset, walls, poles) leave that direction loosely held, and a calm
    # camera's per-frame fits slide along it to one side (a -0.045 m height bias on a calm boulevard-e)
    ground_ridge_steps_m: tuple[float, ...] = (0.04, 0.015)  # ... by parabolic steps through three alignments
    # each, spaced this far in height (m), coarse to fine ...
    ground_ridge_range_m: float = 0.1  # ... moving the height by at most this (m)
    ground_ridge_max_samples: int = 1500  # ... on the near ground samples thinned evenly to at most this many
    hold_on_tracks: bool = True  # on a tracked frame, refine the held explanation alone (with the prior below)
    # and keep it while it explains at least hold_keep_share of the share of tracks it explained when the full
    # search chose it; the seed, ground, line and pair searches run only when it does not
    hold_keep_share: float = 0.97
    hold_prior_deg: float = 0.02  # 1-sigma of the held explanation's prior per frame: the camera does not move
    hold_prior_m: float = 0.02  # ... between frames without evidence, so along the directions the images confuse
    # (pitch with height) the estimate stays where it was instead of wandering on each frame's noise
    pair_search: bool = True  # where the hypotheses disagree: search the support over (pitch, tz), (yaw, ty), (roll, tx)
    pair_search_trigger_deg: float = 0.05  # ... when they differ by more than this in a rotation ...
    pair_search_trigger_m: float = 0.05  # ... or this in a translation
    pair_search_steps_m: tuple[float, ...] = (0.4, 0.2, 0.1, 0.05, 0.025)  # its translation steps, coarse to fine
    pair_search_tracked_m: float = 0.1  # on a frame tracked from the previous one (the tracks agree with where
    # the last explanation put them, so the camera has not jumped), only steps up to this: on a frame the images
    # barely tell apart (the near ground hidden by traffic) a coarse step finds another explanation as well
    # supported by noise, and the held one would flip
    line_search: tuple[float, ...] = (-0.25, 0.0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0, 1.25)
    # --- translation and observability
    translation_prior_m: tuple[float, float, float] = (3.0, 3.0, 3.0)  # weak zero-mean prior on (tx, ty, tz), m
    max_sigma_deg: float = 0.5  # a rotation axis with a 1-sigma beyond this is reported NaN (not observable)
    max_sigma_m: float = 1.0  # a translation axis with a 1-sigma beyond this is reported NaN (not observable)
    sigma_floor: tuple[float, ...] = field(
        default_factory=lambda: (0.02, 0.02, 0.02, 0.05, 0.05, 0.05)
    )  # minimum reported 1-sigma per axis (deg, deg, deg, m, m, m): the residual covariance ignores systematic
    # errors (correlated match noise, off-ground structure), so it is floored at the measured synthetic accuracy
    # --- reference accumulation (update_reference)
    min_support_fraction: float = 0.5  # reference features re-found in fewer of the update frames are pruned

    def __post_init__(self) -> None:
        if self.feature not in ("auto", "sift", "akaze", "orb"):
            raise ValueError(f"feature must be auto | sift | akaze | orb, got {self.feature!r}")
        if self.feature != "auto" and self.feature not in available_features():
            raise ValueError(f"feature {self.feature!r} is not in this OpenCV build; available: {available_features()}")
        if not 0.0 < self.ratio_test <= 1.0:
            raise ValueError(f"ratio_test must be in (0, 1], got {self.ratio_test}")
        if self.max_image_side < 64:
            raise ValueError(f"max_image_side must be at least 64, got {self.max_image_side}")
        if self.max_features < 8:
            raise ValueError(f"max_features must be at least 8, got {self.max_features}")
        if len(self.translation_prior_m) != 3 or min(self.translation_prior_m) <= 0:
            raise ValueError(f"translation_prior_m must be three positive values, got {self.translation_prior_m}")
        if len(self.sigma_floor) != 6:
            raise ValueError(f"sigma_floor must have 6 values, got {self.sigma_floor}")
        if not self.ground_ridge_steps_m or min(self.ground_ridge_steps_m) <= 0 or self.ground_ridge_range_m <= 0:
            raise ValueError(f"ground_ridge_steps_m and ground_ridge_range_m must be positive, got "
                             f"{self.ground_ridge_steps_m} and {self.ground_ridge_range_m}")
        if self.lk_iterations < 1 or self.lk_epsilon_px <= 0:
            raise ValueError(f"lk_iterations must be at least 1 and lk_epsilon_px positive, got "
                             f"{self.lk_iterations} and {self.lk_epsilon_px}")
        if not 0.0 < self.ground_check_blind_correlation <= 1.0:
            raise ValueError(f"ground_check_blind_correlation must be in (0, 1], got {self.ground_check_blind_correlation}")
        if self.ground_ridge_max_samples < 1:
            raise ValueError(f"ground_ridge_max_samples must be at least 1, got {self.ground_ridge_max_samples}")

    @property
    def feature_type(self) -> str:
        """The feature type actually used (``auto`` resolved)."""
        if self.feature != "auto":
            return self.feature
        return "sift" if "sift" in available_features() else "orb"


@dataclass
class HomographyEstimate:
    """The estimator's answer for one frame.

    Attributes:
        offset: (6,) ``[roll, pitch, yaw, tx, ty, tz]`` in display units (deg, deg, deg, m, m, m): the camera's
            motion away from the reference pose. NaN where not observable; all NaN unless ``status == "ok"``.
        sigma: (6,) 1-sigma per axis in the same units; inf where not observable or status is not ok.
        status: one of :data:`STATUSES`.
        inliers: matches consistent with the final 6-DoF fit.
        matches: ratio-test matches between the reference and this frame.
    """

    offset: np.ndarray
    sigma: np.ndarray
    status: str
    inliers: int = 0
    matches: int = 0

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def offset_rad(self) -> np.ndarray:
        """(6,) the offset in library units (radians, metres)."""
        return self.offset * np.array([1 / _DEG] * 3 + [1.0] * 3)

    @classmethod
    def failed(cls, status: str, matches: int = 0, inliers: int = 0) -> "HomographyEstimate":
        return cls(np.full(6, np.nan), np.full(6, np.inf), status, inliers, matches)


def _on_static_structure(frame: "_Frame", p1: np.ndarray) -> np.ndarray:
    """(M,) which tracked points ``p1`` (M, 2), processing pixels, landed inside ``frame`` on its static mask
    (not onto a moving object of this frame)."""
    hp, wp = frame.gray.shape
    xi = np.clip(np.round(p1[:, 0]).astype(int), 0, wp - 1)
    yi = np.clip(np.round(p1[:, 1]).astype(int), 0, hp - 1)
    inside = (p1[:, 0] >= 0) & (p1[:, 0] <= wp - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= hp - 1)
    return inside & (frame.mask[yi, xi] > 0)


# ----------------------------------------------------------------------------- small numpy geometry


def _rotation_with_derivatives(roll: float, pitch: float, yaw: float, derivatives: bool = True) -> np.ndarray:
    """(4, 3, 3): ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (``offset_to_rotation``) and its derivatives by roll, pitch
    and yaw, float64, written out entry by entry: one small array per call instead of a dozen (an estimator's
    inner loop makes several thousand of them a minute of log). ``derivatives`` False: (1, 3, 3), the rotation
    alone."""
    cr, sr, cp, sp, cy, sy = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    spsr, spcr = sp * sr, sp * cr
    rotation = [[cy * cp, cy * spsr - sy * cr, cy * spcr + sy * sr],
                [sy * cp, sy * spsr + cy * cr, sy * spcr - cy * sr],
                [-sp, cp * sr, cp * cr]]
    if not derivatives:
        return np.array([rotation])
    return np.array([
        rotation,
        [[0.0, cy * spcr + sy * sr, -cy * spsr + sy * cr],
         [0.0, sy * spcr - cy * sr, -sy * spsr - cy * cr],
         [0.0, cp * cr, -cp * sr]],
        [[-cy * sp, cy * cp * sr, cy * cp * cr],
         [-sy * sp, sy * cp * sr, sy * cp * cr],
         [-cp, -spsr, -spcr]],
        [[-sy * cp, -sy * spsr - cy * cr, -sy * spcr + cy * sr],
         [cy * cp, cy * spsr - sy * cr, cy * spcr + sy * sr],
         [0.0, 0.0, 0.0]],
    ])


def _rot_xyz_derivatives_batch(angles: np.ndarray) -> np.ndarray:
    """(M, 3, 3, 3): the derivatives of ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (``offset_to_rotation``) by roll, pitch
    and yaw (the second index) of each row of ``angles`` (M, 3) ``[roll, pitch, yaw]`` radians, float64
    (one offset: :func:`_rotation_with_derivatives`)."""
    cr, sr = np.cos(angles[:, 0]), np.sin(angles[:, 0])
    cp, sp = np.cos(angles[:, 1]), np.sin(angles[:, 1])
    cy, sy = np.cos(angles[:, 2]), np.sin(angles[:, 2])
    one, zero = np.ones_like(cr), np.zeros_like(cr)

    def mat(*entries):
        return np.stack(entries, axis=-1).reshape(-1, 3, 3)

    rx = mat(one, zero, zero, zero, cr, -sr, zero, sr, cr)
    ry = mat(cp, zero, sp, zero, one, zero, -sp, zero, cp)
    rz = mat(cy, -sy, zero, sy, cy, zero, zero, zero, one)
    drx = mat(zero, zero, zero, zero, -sr, -cr, zero, cr, -sr)
    dry = mat(-sp, zero, cp, zero, zero, zero, -cp, zero, -sp)
    drz = mat(-sy, -cy, zero, cy, -sy, zero, zero, zero, zero)
    return np.stack([rz @ ry @ drx, rz @ dry @ rx, drz @ ry @ rx], axis=1)


def _camera_rotations(d: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
    """(M, 3, 3) ``R_d C_R^T`` (rows: ego -> moved camera, applied to row vectors) of offsets ``d`` (M, 6)."""
    if len(d) == 1:
        return _rotation_with_derivatives(float(d[0, 0]), float(d[0, 1]), float(d[0, 2]), derivatives=False) @ T_ref[:3, :3].T
    return offset_to_rotation(d) @ T_ref[:3, :3].T


def _ray_terms(rot: np.ndarray, t: np.ndarray, rays: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(P, Q)``, (M, N, 3) and (M, 1, 3): the homogeneous pixel of reference feature n (``rays`` (N, 3) unit
    ego rays) at inverse depth ``w`` (1/m) seen by moved camera m (``rot`` (M, 3, 3) from
    :func:`_camera_rotations`, ``t`` (M, 3) m) is ``P[m, n] - w Q[m]``: linear in ``w``, so one product serves
    every depth tried (:func:`_pixels_from_terms`)."""
    a = rot @ K.T
    return rays @ a, t[:, None, :] @ a


def _pixels_from_terms(terms: tuple[np.ndarray, np.ndarray], inv_depth: np.ndarray) -> np.ndarray:
    """Pixels (M, N, 2) of :func:`_ray_terms` at inverse depths ``inv_depth`` (N,) or (M, N), 1/m; NaN behind
    the camera."""
    p, q = terms
    w = inv_depth if inv_depth.ndim == 2 else inv_depth[None, :]
    uvw = p - w[:, :, None] * q
    z = uvw[..., 2]
    return uvw[..., :2] / np.where(z > 1e-9, z, np.nan)[..., None]


def _project(rot: np.ndarray, t: np.ndarray, rays: np.ndarray, inv_depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (M, N, 2) of reference features (``rays`` (N, 3) unit ego rays, ``inv_depth`` (N,) or (M, N)
    1/m) seen by M moved cameras (``rot`` (M, 3, 3) from :func:`_camera_rotations`, ``t`` (M, 3) m); NaN
    behind the camera. See :meth:`HomographyEstimator.predict_pixels`."""
    return _pixels_from_terms(_ray_terms(rot, t, rays, K), inv_depth)


def _project_with_jacobian(d: np.ndarray, rays: np.ndarray, inv_depth: np.ndarray, K: np.ndarray,
                           T_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_project` of offsets ``d`` (M, 6) as pixels (M, N, 2), and the Jacobian (M, N, 2, 6) by the
    offset (per radian, per metre); NaN behind the camera."""
    if len(d) == 1:
        pix, jac, _, _ = _project_one_with_jacobian(d[0], rays, np.reshape(inv_depth, -1), K, T_ref)
        return pix[None], jac[None]
    a = _camera_rotations(d, T_ref) @ K.T  # (M, 3, 3)
    w = inv_depth if inv_depth.ndim == 2 else np.broadcast_to(inv_depth[None, :], (len(d), len(rays)))
    v = rays[None, :, :] - w[:, :, None] * d[:, None, 3:]
    uvw = v @ a
    # d uvw_j / d angle_k = (v dR_k C K^T)_j; d uvw_j / d t_l = -w (R_d C K^T)_lj. Laid out (M, N, 3 j, 6) so
    # the Jacobian comes out (M, N, 2, 6) without a transpose.
    m, n = v.shape[:2]
    d_uvw = np.empty((m, n, 3, 6))
    b = _rot_xyz_derivatives_batch(d[:, :3]) @ (T_ref[:3, :3].T @ K.T)  # (M, 3 k, 3 i, 3 j)
    # sum_i v_i b_kij as one matrix product per offset: (N, 3 i) @ (3 i, 3 j x 3 k)
    d_uvw[..., :3] = (v @ b.transpose(0, 2, 3, 1).reshape(m, 3, 9)).reshape(m, n, 3, 3)
    d_uvw[..., 3:] = -w[:, :, None, None] * a.transpose(0, 2, 1)[:, None, :, :]
    z = uvw[..., 2]
    z = np.where(z > 1e-9, z, np.nan)  # behind the camera: NaN pixels and Jacobian
    pix = uvw[..., :2] / z[..., None]
    jac = (d_uvw[:, :, :2, :] - pix[..., None] * d_uvw[:, :, 2:3, :]) / z[..., None, None]  # (M, N, 2, 6)
    return pix, jac


def _project_one_with_jacobian(d: np.ndarray, rays: np.ndarray, inv_depth: np.ndarray, K: np.ndarray,
                               T_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_project_with_jacobian` of one offset ``d`` (6,) at inverse depths ``inv_depth`` (N,) 1/m, as
    pixels (N, 2) and Jacobian (N, 2, 6), with what a Gauss-Newton step reuses: ``a`` (3, 3), the moved
    camera's ``R_d C_R^T K^T`` (a feature's homogeneous pixel is ``(ray - w t) a``), and each feature's
    homogeneous depth ``z`` (N,) (NaN behind the camera). The fit's inner loop: the rotation and its three
    derivatives go through one matrix product with the rays."""
    rd = _rotation_with_derivatives(float(d[0]), float(d[1]), float(d[2])) @ (T_ref[:3, :3].T @ K.T)  # (4, 3, 3)
    a = rd[0]
    v = rays - inv_depth[:, None] * d[3:]  # (N, 3)
    # columns: uvw, then d uvw / d roll, pitch, yaw (d uvw_j / d angle_k = (v dR_k C K^T)_j)
    full = v @ rd.transpose(1, 0, 2).reshape(3, 12)  # (N, 12)
    n = len(v)
    d_uvw = np.empty((n, 3, 6))
    d_uvw[:, :, :3] = full[:, 3:].reshape(n, 3, 3).transpose(0, 2, 1)
    d_uvw[:, :, 3:] = -inv_depth[:, None, None] * a.T[None]  # d uvw_j / d t_l = -w (R_d C K^T)_lj
    z = full[:, 2]
    z = np.where(z > 1e-9, z, np.nan)  # behind the camera: NaN pixels and Jacobian
    pix = full[:, :2] / z[:, None]
    jac = (d_uvw[:, :2, :] - pix[:, :, None] * d_uvw[:, 2:3, :]) / z[:, None, None]  # (N, 2, 6)
    return pix, jac, a, z


def _euler(r: np.ndarray) -> np.ndarray:
    """Inverse of ``offset_to_rotation``: ``[roll, pitch, yaw]`` radians (``math.hypot``, one frame at a time)."""
    yaw = math.atan2(r[1, 0], r[0, 0])
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    roll = math.atan2(r[2, 1], r[2, 2])
    return np.array([roll, pitch, yaw])


def _check_calibration(image: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(image, np.ndarray) or image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(
            f"image must be an (H, W, 3) uint8 RGB array, got {getattr(image, 'shape', None)} {getattr(image, 'dtype', None)}"
        )
    K = np.asarray(K, np.float64)
    T = np.asarray(T, np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4):
        raise ValueError(f"K must be (3, 3) and T_nominal (4, 4), got {K.shape} and {T.shape}")
    if not (np.all(np.isfinite(K)) and np.all(np.isfinite(T))):
        raise ValueError("K and T_nominal must be finite")
    return K, T


@dataclass
class _Frame:
    """Features of one frame on static structure, keypoints in input-image pixels."""

    points: np.ndarray  # (N, 2) float64 pixel coordinates of the input image
    descriptors: np.ndarray | None  # (N, D)
    texture: float  # mean |Laplacian| over the static mask at processing scale
    scale: float  # processing scale (processing px = scale * input px)
    size: tuple[int, int]  # input (width, height)
    gray: np.ndarray | None = None  # processing-scale grey image
    mask: np.ndarray | None = None  # processing-scale static mask (255 = static structure)


@dataclass
class _Reference:
    frame: _Frame
    K: np.ndarray
    T: np.ndarray
    rays_ego: np.ndarray  # (N, 3) unit ego-frame ray of every reference keypoint
    inv_depth: np.ndarray  # (N,) 1 / distance along the ray to the ground (0: at infinity)
    support: np.ndarray  # (N,) update frames in which the keypoint was an inlier
    corners: np.ndarray  # (M, 2) Shi-Tomasi corners (input pixels) tracked by LK
    corner_rays: np.ndarray  # (M, 3)
    corner_inv_depth: np.ndarray  # (M,)
    corner_support: np.ndarray  # (M,)
    # (M, 2, 2) per corner the square root of its structure tensor scaled to 1 along its strongest direction
    # (the residual's whitening, aperture_weights), or None
    corner_whitening: np.ndarray | None = None
    updates: int = 0
    # the static near ground's band-passed grey values (S,) and their rays (S, 3) and inverse depths (S,)
    # (ground_check); empty without a grey image
    ground_values: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    ground_rays: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    ground_inv_depth: np.ndarray = field(default_factory=lambda: np.zeros(0))
    # (S,) -1 for the farther half of the samples, 0 / 1 for the nearer half's left / right of the image
    ground_side: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


class HomographyEstimator:
    """Reference-image pose-offset estimator for a static camera (see the module docstring).

    Usage::

        est = HomographyEstimator()
        est.set_reference(ref.image, ref.K, ref.T_nominal, ref.boxes_2d)
        result = est.estimate(frame.image, frame.K, frame.T_nominal, frame.boxes_2d)
        if result.ok: result.offset  # deg, deg, deg, m, m, m
    """

    def __init__(self, config: HomographyConfig | None = None):
        self.config = config or HomographyConfig()
        self._reference: _Reference | None = None
        #: frames whose features were detected and described (the rest were tracked from the previous frame)
        self.described_frames = 0
        #: frames whose explanation came from the full search (the rest kept the held one, ``hold_on_tracks``)
        self.searched_frames = 0
        # (homography, share of tracks within the RANSAC threshold of it when the descriptors gave it) of the
        # last ok frame: seeds and gates the next frame's tracks
        self._previous_H: tuple[np.ndarray, float] | None = None
        self._last_offset: np.ndarray | None = None  # offset (display units) of the last ok frame
        self._last_d: np.ndarray | None = None  # ... and the model's offset (rad, m) from the reference pose
        self._last_H: np.ndarray | None = None  # ... and its homography (seeds the tracking fallback)
        self._held_share: float | None = None  # share of the tracks the full search's choice explained
        self._near_ref: float | None = None  # recent near-ground tracks agreeing with the explanation (reacquire)
        self._near_counts: list[float] = []  # ... the counts it is the median of
        #: frames whose near ground was searched for (``reacquire_ground``), and re-acquired by a candidate
        self.reacquire_searches = 0
        self.reacquired_frames = 0
        #: frames refused because their explanation aligned the near ground worse than the held one
        #: (``ground_check``)
        self.unsupported_switches = 0
        #: the last frame's hypotheses: (name, support, offset rad/m) each (diagnostics)
        self.last_hypotheses: list = []
        self._sky_cache: tuple | None = None  # (image size, scale, K, T) -> sky mask of that calibration
        feature = self.config.feature_type
        self._feature = feature
        self._norm = cv2.NORM_HAMMING if feature in ("orb", "akaze") else cv2.NORM_L2
        self._matcher = cv2.BFMatcher(self._norm, crossCheck=False)

    def __getstate__(self) -> dict:
        """The estimator's state without its OpenCV matcher and its sky-mask cache (both rebuilt on demand)."""
        state = dict(self.__dict__)
        state.pop("_matcher", None)
        state["_sky_cache"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._sky_cache = None
        self._matcher = cv2.BFMatcher(self._norm, crossCheck=False)

    # ------------------------------------------------------------------ reference

    @property
    def has_reference(self) -> bool:
        return self._reference is not None

    @property
    def reference_features(self) -> int:
        """Keypoints in the reference (0 without one)."""
        return 0 if self._reference is None else len(self._reference.frame.points)

    @property
    def reference_points(self) -> np.ndarray:
        """(N, 2) pixels of the reference's keypoints at processing scale (empty without a reference)."""
        return np.zeros((0, 2)) if self._reference is None else self._reference.frame.points.copy()

    @property
    def reference_corners(self) -> int:
        """Corners the reference keeps for frame-to-frame tracking (0 without one)."""
        return 0 if self._reference is None else len(self._reference.corners)

    def set_reference(self, image: np.ndarray, K: np.ndarray, T_nominal: np.ndarray,
                      boxes_2d: np.ndarray | None = None) -> None:
        """Take the reference frame: features on static structure of an image taken at the pose ``T_nominal``.

        Args:
            image: (H, W, 3) uint8 RGB.
            K: (3, 3) intrinsics of ``image``.
            T_nominal: (4, 4) ego -> camera extrinsic of the reference pose (the offsets are measured from it).
            boxes_2d: (N, 4) ``x1, y1, x2, y2`` pixels of moving objects to mask, or None.

        Raises:
            ValueError: malformed inputs, or a reference without usable texture/features (a black frame is no reference).
        """
        K, T = _check_calibration(image, K, T_nominal)
        frame = self._features(image, K, T, boxes_2d)
        if frame.texture < self.config.min_texture or len(frame.points) < self.config.min_features:
            raise ValueError(
                f"reference frame has too little static texture ({len(frame.points)} features, texture {frame.texture:.2f})"
            )
        rays, inv_depth = self.ground_rays(frame.points, K, T)
        corners = self._corners(frame)
        c_rays, c_inv = self.ground_rays(corners, K, T)
        self._reference = _Reference(frame, K, T, rays, inv_depth, np.zeros(len(rays), np.int64),
                                     corners, c_rays, c_inv, np.zeros(len(corners), np.int64),
                                     corner_whitening=self._aperture_whitening(frame, corners))
        if self.config.ground_check:
            self._sample_ground(self._reference)
        self._previous_H = None
        self._last_offset = None
        self._last_d = None
        self._last_H = None
        self._held_share = None
        self._near_ref = None
        self._near_counts = []

    def update_reference(self, image: np.ndarray, K: np.ndarray, T_nominal: np.ndarray,
                         boxes_2d: np.ndarray | None = None) -> HomographyEstimate:
        """Accumulate a healthy frame into the reference: count which reference features it re-finds.

        The frame is estimated against the reference; if that is ``ok`` every reference feature that is an
        inlier gains support. After two or more accepted frames, features found in fewer than
        ``min_support_fraction`` of them (unmasked parked or slow objects, shadows, noise) are pruned, so the
        reference converges to the static structure. Frames that are not ``ok`` change nothing.

        Returns:
            the estimate of the frame against the (previous) reference.
        """
        result, used = self._estimate(image, K, T_nominal, boxes_2d)
        ref = self._reference
        if ref is None or not result.ok or used is None:
            return result
        kind, idx = used
        (ref.corner_support if kind == "lk" else ref.support)[idx] += 1
        ref.updates += 1
        if ref.updates >= 2:
            need = max(self.config.min_features, 4 * self.config.min_inliers)
            if kind == "lk":
                keep = ref.corner_support >= self.config.min_support_fraction * ref.updates
                if keep.sum() >= need:
                    ref.corners, ref.corner_rays = ref.corners[keep], ref.corner_rays[keep]
                    ref.corner_inv_depth, ref.corner_support = ref.corner_inv_depth[keep], ref.corner_support[keep]
                    if ref.corner_whitening is not None:
                        ref.corner_whitening = ref.corner_whitening[keep]
            else:
                keep = ref.support >= self.config.min_support_fraction * ref.updates
                if keep.sum() >= need:
                    f = ref.frame
                    ref.frame = _Frame(f.points[keep], f.descriptors[keep], f.texture, f.scale, f.size, f.gray, f.mask)
                    ref.rays_ego, ref.inv_depth, ref.support = ref.rays_ego[keep], ref.inv_depth[keep], ref.support[keep]
        return result

    # ------------------------------------------------------------------ estimate

    def estimate(self, image: np.ndarray, K: np.ndarray, T_nominal: np.ndarray,
                 boxes_2d: np.ndarray | None = None) -> HomographyEstimate:
        """The camera's offset from the reference pose seen in ``image``.

        Args:
            image: (H, W, 3) uint8 RGB (any size; ``K`` must be its intrinsics).
            K: (3, 3) intrinsics of ``image``.
            T_nominal: (4, 4) the calibration the unit believes in (used for the sky mask of this frame only;
                the offset is measured from the reference pose).
            boxes_2d: (N, 4) ``x1, y1, x2, y2`` pixels of moving objects to mask, or None.
        """
        return self._estimate(image, K, T_nominal, boxes_2d)[0]

    def _estimate(self, image, K, T_nominal, boxes_2d) -> tuple[HomographyEstimate, np.ndarray | None]:
        cfg = self.config
        K, T = _check_calibration(image, K, T_nominal)
        ref = self._reference
        if ref is None:
            return HomographyEstimate.failed("no_reference"), None
        previous_H, self._previous_H = self._previous_H, None  # set again below if this frame is ok
        frame = self._prepare(image, K, T, boxes_2d)
        if frame.texture < cfg.min_texture or frame.texture < cfg.min_sharpness_ratio * ref.frame.texture:
            return HomographyEstimate.failed("low_texture"), None
        thr = cfg.ransac_threshold_px / frame.scale
        # The camera barely moves between frames: the last frame's homography seeds and gates LK tracks of the
        # reference corners, without descriptors (SIFT detection and matching are most of the cost). Too few
        # tracks agreeing with it falls back to the descriptor path.
        tracks = None if previous_H is None else self._tracks_agreeing_with(ref, frame, *previous_H)
        close_to_seed = None
        reacquired = reacquired_agree = None  # a candidate that re-acquired the near ground, its agreeing tracks
        if tracks is not None:
            *tracks, close_to_seed = tracks
            held_close = close_to_seed if cfg.track_with_model else None  # close to the explanation's seeds
            found = self._reacquire_ground(ref, frame, *tracks, held_close=held_close)
            if found is not None:
                reacquired, tracks, (reacquired_agree, old_slot) = found
                close_to_seed = np.append(close_to_seed, False)[old_slot]
        from_tracks = tracks is not None
        if not from_tracks and cfg.track_fallback:
            # a fast shake: the descriptors may match too little of a moved frame (too few features survive
            # the ratio test and RANSAC), while LK seeded by the last ok frame's homography still follows it
            frame_d = self._describe(frame)
            fallback = self._descriptor_fit_is_weak(ref, frame_d, thr)
            if fallback:
                fb = self._fallback_tracks(ref, frame, thr)
                if fb is not None:
                    H, agreement, tracks = fb
                    previous_H = (H, agreement)
                    from_tracks = True
            frame = frame_d
        if from_tracks:
            H, agreement = previous_H
            n_matches = len(tracks[0])
        else:
            frame = self._describe(frame) if frame.descriptors is None else frame
            if len(frame.points) < cfg.min_features or frame.descriptors is None:
                return HomographyEstimate.failed("too_few_features"), None

            ref_idx, cur_idx = self._match(ref.frame.descriptors, frame.descriptors)
            n_matches = len(ref_idx)
            if n_matches < max(cfg.min_matches, 8):
                return HomographyEstimate.failed("too_few_inliers", n_matches), None
            p_ref = ref.frame.points[ref_idx]
            p_cur = frame.points[cur_idx]

            # Homography RANSAC (processing-scale threshold): the consistent set and the rotation seed.
            H, mask = cv2.findHomography(p_ref, p_cur, cv2.RANSAC, thr, maxIters=cfg.ransac_max_iters,
                                         confidence=cfg.ransac_confidence)
            if H is None or mask is None or not np.all(np.isfinite(H)):
                return HomographyEstimate.failed("degenerate", n_matches), None
            ransac_in = mask.ravel().astype(bool)
            if ransac_in.sum() < cfg.min_inliers:
                return HomographyEstimate.failed("too_few_inliers", n_matches, int(ransac_in.sum())), None
            # a re-seed: the new homography seeds the tracks, and so does the last explanation (a homography
            # brings one plane only; where the descriptors re-seed on noise the explanation still holds)
            tracks = self._track(ref, frame, H, self._explanation_pixels(ref), both=True) if cfg.refine_lk else None
            found = None if tracks is None else self._reacquire_ground(ref, frame, *tracks)
            if found is not None:
                reacquired, tracks, (reacquired_agree, _) = found
        seed = self._rotation_seed(H, ref.K, K, ref.T)
        if seed is None or np.degrees(np.abs(seed)).max() > cfg.max_rotation_deg:
            return HomographyEstimate.failed("degenerate", n_matches), None

        kind = "desc"
        whitening = None  # the descriptors' keypoints are matched, not tracked: no LK window to weigh by
        if not from_tracks:
            rays, inv_depth = ref.rays_ego[ref_idx], ref.inv_depth[ref_idx]
            p_ref_used = p_ref
            use = ransac_in
        if tracks is not None and (from_tracks or len(tracks[0]) >= 2 * cfg.min_inliers):
            kind = "lk"
            ref_idx, p_cur = tracks
            rays, inv_depth = ref.corner_rays[ref_idx], ref.corner_inv_depth[ref_idx]
            p_ref_used = ref.corners[ref_idx]
            whitening = None if ref.corner_whitening is None else ref.corner_whitening[ref_idx]
            use = close_to_seed if close_to_seed is not None else self._close_to_seed(ref, ref_idx, p_cur, H, None, thr)
            if reacquired_agree is not None:
                use = use | reacquired_agree
            if not from_tracks:
                agreement = float(use.mean())
            if use.sum() < cfg.min_inliers:
                return HomographyEstimate.failed("too_few_inliers", n_matches, int(use.sum())), None
        inl_thr = cfg.inlier_threshold_px / frame.scale
        huber = cfg.huber_px / frame.scale
        # Hypotheses of the same images, each refined by the rounds below and judged by the same rule (the
        # images' support): the rotation nearest to the homography (every static point moved by K R K^-1);
        # the near ground alone (a height or sideways change moves the near ground much more than the far
        # structure; a rotation-only seed reads it as pitch / yaw and the off-ground structure, whose depth
        # the reference cannot know, then agrees with that); and the explanation held on the last frame (a
        # re-seed must not replace it unless the images support the new one better).
        self.last_hypotheses = []
        gain = cfg.free_depth_gain_px / frame.scale
        hold = None
        if cfg.hold_on_tracks and from_tracks and kind == "lk" and self._last_d is not None and reacquired is None:
            hold = (self._last_d.copy(), np.array([math.radians(cfg.hold_prior_deg)] * 3 + [cfg.hold_prior_m] * 3))
        held_fit, keep = self._held_on_tracks(hold, rays, inv_depth, p_cur, use, K, ref.T, huber, inl_thr, gain,
                                              whitening)
        best = held_fit if keep else None
        band = None  # the frame band-passed for ground_check, where a search or a switch needs it
        if best is None:
            self.searched_frames += 1
            extra = () if reacquired is None else (("reacquired", reacquired),)
            align = None
            if cfg.ground_check:
                band = self._band_pass(frame.gray)

                def align(ds):
                    return self._ground_alignments(ref, frame, band, ds)
            best, failure = self._search(seed, use, rays, inv_depth, p_cur, p_ref_used, K, ref.T, huber, inl_thr,
                                         gain, thr, held_fit, extra, align, whitening)
            if best is not None:
                self._held_share = best[3] / len(p_cur)
            if best is not held_fit:
                hold = None
        if best is None:
            return HomographyEstimate.failed(failure, n_matches, int(use.sum())), None

        weights = self._depth_weights(best[2], inv_depth)
        d, use, inv_depth = best[0], best[1], best[2]
        n_in = int(use.sum())
        if n_in < cfg.min_inliers or n_in < cfg.min_inlier_fraction * n_matches:
            return HomographyEstimate.failed("too_few_inliers", n_matches, n_in), None
        width, height = frame.size
        spread = np.std(p_cur[use], axis=0) / np.array([width, height], np.float64)
        if spread.min() < cfg.min_spread_frac:
            return HomographyEstimate.failed("degenerate", n_matches, n_in), None

        # Final fit on the final inlier set. The fit's offset is already the project's offset from the reference
        # pose (predict_pixels moves the camera as reco.geometry.apply_offset does), reported in deg / m.
        d, cov, ok = self._gauss_newton(d, rays[use], inv_depth[use], p_cur[use], K, ref.T, huber, hold=hold,
                                        weights=None if weights is None else weights[use],
                                        whitening=None if whitening is None else whitening[use])
        if not ok or not np.all(np.isfinite(d)):
            return HomographyEstimate.failed("degenerate", n_matches, n_in), None
        offset = offset_to_display(d)
        scale = np.array([_DEG] * 3 + [1.0] * 3)
        sigma = np.sqrt(np.clip(np.diag(cov), 0.0, None)) * scale
        sigma = np.maximum(sigma, np.asarray(cfg.sigma_floor, np.float64))
        limits = np.array([cfg.max_sigma_deg] * 3 + [cfg.max_sigma_m] * 3)
        unobservable = ~np.isfinite(sigma) | (sigma > limits)
        offset[unobservable] = np.nan
        sigma[unobservable] = np.inf
        if unobservable[:3].any():  # without the rotation nothing is trustworthy
            return HomographyEstimate.failed("degenerate", n_matches, n_in), None
        if cfg.ground_check and self._last_offset is not None and not self._agrees_with_last(offset):
            # a switch of explanation: the images (their near ground), not the matched features alone, decide
            # where the reference has enough of it and the two explanations put it apart
            apart = self._ground_shifts_px(d, self._last_d[None])[0] >= cfg.ground_check_min_shift_px
            if apart and len(ref.ground_values) >= cfg.ground_check_min_samples:
                band = self._band_pass(frame.gray) if band is None else band
                new_align, held_align = self._ground_alignments(ref, frame, band, np.stack([d, self._last_d]))
                # (a switch needs the ground's support: a failed frame costs a gap, a wrong switch an episode)
                if not self._ground_prefers(new_align, held_align, every_side=False,
                                            least=cfg.ground_check_min_alignment,
                                            blind=self._sides_blind(ref, d, self._last_d)):
                    self.unsupported_switches += 1
                    return HomographyEstimate.failed("unsupported_switch", n_matches, n_in), None
        if cfg.ground_ridge and len(ref.ground_values) >= cfg.ground_check_min_samples:
            # after the switch is judged (on the fit itself: a move towards the ground's best would favour the
            # new explanation in that judgement)
            band = self._band_pass(frame.gray) if band is None else band
            moved = self._along_ground_ridge(ref, frame, band, d)
            if moved is not d:
                d = moved
                offset = offset_to_display(d)
                offset[unobservable] = np.nan

        if cfg.track_from_previous and kind == "lk" and (from_tracks or self._agrees_with_last(offset)):
            # The next frame is tracked and gated with this same homography (not one refitted to the final
            # inliers: the 6-DoF fit's weak axes, roll above all, depend on which tracks start in its inlier
            # set); once fewer tracks agree with it (track_min_agreement) the descriptors seed again. Tracked
            # from the explanation instead (track_with_model), the share is that of the explanation's pixels.
            if cfg.track_with_model and not from_tracks:
                agreement = float(self._close_to_seed(ref, ref_idx, p_cur, H, self._model_pixels(ref, d), thr).mean())
            self._previous_H = (H, agreement)
        self._last_H = H
        self._last_offset = offset
        self._last_d = d.copy()
        if kind == "lk":
            self._note_near_ground(ref, ref_idx, p_cur, d, thr)
        return HomographyEstimate(offset, sigma, "ok", n_in, n_matches), (kind, ref_idx[use])

    def _near_ground_agreeing(self, ref: _Reference, idx: np.ndarray, p_cur: np.ndarray, d: np.ndarray,
                              thr: float) -> np.ndarray:
        """(N,) which tracks (reference corners ``idx`` at ``p_cur``) are near-ground corners (ground nearer than
        ``near_ground_m``) within ``thr`` of where the offset ``d`` puts them."""
        near = ref.corner_inv_depth[idx] >= 1.0 / self.config.near_ground_m
        with np.errstate(invalid="ignore"):
            return near & (np.linalg.norm(self._model_pixels(ref, d)[idx] - p_cur, axis=1) < thr)

    def _note_near_ground(self, ref: _Reference, idx: np.ndarray, p_cur: np.ndarray, d: np.ndarray,
                          thr: float) -> None:
        """Keep the recent count of near-ground tracks agreeing with the explanation (``reacquire_ground``)."""
        count = float(self._near_ground_agreeing(ref, idx, p_cur, d, thr).sum())
        self._near_counts = (self._near_counts + [count])[-self.config.reacquire_window_frames:]
        self._near_ref = float(np.median(self._near_counts))

    def _reacquire_ground(self, ref: _Reference, frame: _Frame, idx: np.ndarray, p_cur: np.ndarray,
                          held_close: np.ndarray | None = None):
        """On a tracked frame whose near-ground tracks stopped agreeing with the held explanation (fewer than
        ``reacquire_drop`` of their recent count): the candidate offsets along the confused pairs
        (:meth:`_ground_candidates`) scored by how many near-ground corners LK finds where each puts them, from
        the reference warped onto the frame by that candidate's ground plane. The best, if it brings
        ``reacquire_gain`` times the held explanation's agreement: (its offset, the frame's tracks with its
        near-ground tracks joined ((corner index, pixels)), (which joined tracks agree with it, the index of each
        joined track's old track or the new-track slot)); None otherwise. ``held_close``: which tracks are within
        the RANSAC threshold of where the held explanation puts them, when the caller has it (the tracking gate
        seeded by that explanation); computed here otherwise."""
        cfg = self.config
        if not cfg.reacquire_ground or self._last_d is None or self._near_ref is None:
            return None
        if self._near_ref < cfg.reacquire_min_near:
            return None
        thr = cfg.ransac_threshold_px / frame.scale
        if held_close is None:
            held_near = self._near_ground_agreeing(ref, idx, p_cur, self._last_d, thr)
        else:
            held_near = held_close & (ref.corner_inv_depth[idx] >= 1.0 / cfg.near_ground_m)
        if held_near.sum() >= cfg.reacquire_drop * self._near_ref:
            return None
        self.reacquire_searches += 1
        near = np.nonzero(ref.corner_inv_depth >= 1.0 / cfg.near_ground_m)[0]
        probe = near[:cfg.reacquire_probe_corners]  # goodFeaturesToTrack lists the strongest first
        candidates = np.concatenate([self._last_d[None], self._ground_candidates(ref)])
        scores = np.array([self._warped_near_tracks(ref, frame, d, probe, backward=False)[0].size
                           for d in candidates])
        best = int(np.argmax(scores))
        if best == 0 or scores[best] < max(cfg.reacquire_gain * scores[0], 0.5 * cfg.reacquire_min_near):
            return None
        d_best = candidates[best]
        new_idx, new_p = self._warped_near_tracks(ref, frame, d_best, near, backward=True)
        if len(new_idx) < 0.5 * cfg.reacquire_min_near:
            return None
        self.reacquired_frames += 1
        # join: a corner tracked both ways keeps the candidate's track (the held explanation's lost the ground)
        keep_old = ~np.isin(idx, new_idx)
        joined_idx = np.concatenate([idx[keep_old], new_idx])
        joined_p = np.concatenate([p_cur[keep_old], new_p])
        order = np.argsort(joined_idx, kind="stable")
        joined_idx, joined_p = joined_idx[order], joined_p[order]
        # where each joined track's "close to the held explanation" flag comes from: its old slot, or a new one
        old_slot = np.concatenate([np.nonzero(keep_old)[0], np.full(len(new_idx), len(idx))])[order]
        agrees = self._near_ground_agreeing(ref, joined_idx, joined_p, d_best, thr)
        return d_best, (joined_idx, joined_p), (agrees, old_slot)

    def _band_pass(self, gray: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
        """The grey image (processing scale) blurred at the two sigmas of ``ground_check_band_px``, for
        :meth:`_band_at`: (fine (H, W), coarse at half resolution) float32; the coarse one is blurred after a
        ``pyrDown`` (whose own kernel is about 1.1 px), a third of the cost of blurring at full resolution."""
        if gray is None:
            return None
        g = gray.astype(np.float32)
        fine_px, coarse_px = self.config.ground_check_band_px
        fine = cv2.GaussianBlur(g, (0, 0), fine_px)
        coarse = cv2.pyrDown(g)
        sigma_half = math.sqrt(max(coarse_px ** 2 - _PYRDOWN_SIGMA_PX ** 2, 0.0)) / 2.0
        if sigma_half > 0:
            coarse = cv2.GaussianBlur(coarse, (0, 0), sigma_half)
        return fine, coarse

    @staticmethod
    def _band_at(band: tuple[np.ndarray, np.ndarray], u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The band-passed grey value (the difference of :meth:`_band_pass`'s blurs) at processing pixels
        ``u``, ``v`` (any equal shapes, inside the image; bilinear), float64."""
        fine, coarse = band
        shape = np.shape(u)
        # remap's maps must be under 32767 on a side: rows of 4096, the last one padded
        n = int(np.prod(shape))
        rows = max(1, -(-n // 4096))
        u32 = np.zeros(rows * 4096, np.float32)
        v32 = np.zeros(rows * 4096, np.float32)
        u32[:n], v32[:n] = np.ravel(u), np.ravel(v)
        u32, v32 = u32.reshape(rows, 4096), v32.reshape(rows, 4096)
        # pyrDown keeps the even pixels: full-resolution pixel x is half-resolution x / 2
        # (the last full-resolution row and column of an even-sized image fall half a pixel past the coarse
        # image's: its edge is repeated, not taken as 0)
        out = (cv2.remap(fine, u32, v32, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
               - cv2.remap(coarse, u32 * 0.5, v32 * 0.5, cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_REPLICATE).astype(np.float64))
        return out.ravel()[:n].reshape(shape)

    def _sample_ground(self, ref: _Reference) -> None:
        """Sample the reference's static ground nearer than ``ground_check_range_m`` (``ground_check``)."""
        cfg, f = self.config, ref.frame
        band = self._band_pass(f.gray)
        if band is None:
            return
        hp, wp = f.gray.shape
        step = max(1, int(cfg.ground_check_step_px))
        vv, uu = np.mgrid[step // 2:hp:step, step // 2:wp:step]
        uu, vv = uu.ravel(), vv.ravel()
        static = f.mask[vv, uu] > 0
        uu, vv = uu[static], vv[static]
        pixels = (np.stack([uu, vv], axis=1).astype(np.float64) + 0.5) / f.scale - 0.5
        rays, inv_depth = self.ground_rays(pixels, ref.K, ref.T)
        near = np.nonzero(inv_depth >= 1.0 / cfg.ground_check_range_m)[0]
        near = near[::max(1, -(-len(near) // cfg.ground_check_max_samples))]
        ref.ground_values = self._band_at(band, uu[near].astype(np.float64), vv[near].astype(np.float64))
        ref.ground_rays, ref.ground_inv_depth = rays[near], inv_depth[near]
        if len(near):
            right = (uu[near] >= wp / 2).astype(np.int64)
            ref.ground_side = np.where(inv_depth[near] >= np.median(inv_depth[near]), right, -1)

    def _ground_shifts_px(self, d: np.ndarray, others: np.ndarray) -> np.ndarray:
        """(M,) root-mean-square distance (processing pixels) between where the offset ``d`` (6,) and each of
        ``others`` (M, 6) put the reference's near-ground samples (``ground_check``); 0 without samples."""
        ref = self._reference
        if ref is None or not len(ref.ground_values):
            return np.zeros(len(others))
        ds = np.concatenate([np.asarray(d, np.float64)[None], np.asarray(others, np.float64)])
        p = _project(_camera_rotations(ds, ref.T), ds[:, 3:], ref.ground_rays, ref.ground_inv_depth, ref.K)
        with np.errstate(invalid="ignore"):
            dist2 = ((p[1:] - p[:1]) ** 2).sum(axis=2)
        return np.sqrt(np.nanmean(dist2, axis=1)) * ref.frame.scale

    def _along_ground_ridge(self, ref: _Reference, frame: _Frame, band: tuple | None, d: np.ndarray) -> np.ndarray:
        """The offset ``d`` (6,; rad, m) moved along the pitch / height ridge to where the reference's near ground
        aligns best with the frame (``ground_ridge``), or ``d`` itself where that does not align the ground better
        over the whole of it and on both sides (:meth:`_ground_prefers`), or where the ground is not seen under
        ``d`` (an alignment under ``ground_check_min_alignment``).

        The ridge is the height changed by ``s`` metres with the pitch that keeps the far structure in place
        (:meth:`_compensating_rotations`, linear in ``s`` over these few centimetres). Its best ``s`` is found by
        parabolic steps (``ground_ridge_steps_m``) through the whole-ground correlation at three points each,
        within ``ground_ridge_range_m``."""
        cfg = self.config
        unit_m = 0.05  # the step the ridge's direction is measured over (any few centimetres: it is linear there)
        moved = self._pair_candidates(d, [(1, 5, 1.0, "far")], unit_m, ref.corner_rays, ref.corner_inv_depth,
                                      ref.K, ref.T)[0]
        direction = (moved - d) / unit_m  # per metre of height
        stride = max(1, -(-len(ref.ground_values) // cfg.ground_ridge_max_samples))
        at_m, at_d = 0.0, None
        for h in cfg.ground_ridge_steps_m:
            s = at_m + np.array([-h, 0.0, h])
            a = self._ground_alignments(ref, frame, band, d[None] + s[:, None] * direction[None], stride)
            if at_d is None:
                at_d = a[1]  # d's own alignment, the one a move must beat
                if not np.all(at_d >= cfg.ground_check_min_alignment):  # (NaN: a side unseen)
                    return d
            whole = a[:, 0]
            if not np.isfinite(whole).all():
                return d
            curvature = whole[0] - 2.0 * whole[1] + whole[2]
            if curvature < 0:  # a peak: the parabola's vertex, no farther than one step
                at_m += float(np.clip(h * (whole[0] - whole[2]) / (2.0 * curvature), -h, h))
            else:  # no peak between: towards the better end
                at_m = float(s[int(np.argmax(whole))])
            at_m = float(np.clip(at_m, -cfg.ground_ridge_range_m, cfg.ground_ridge_range_m))
        candidate = d + at_m * direction
        a = self._ground_alignments(ref, frame, band, candidate[None], stride)[0]
        return candidate if self._ground_prefers(a, at_d) else d

    def _ground_alignments(self, ref: _Reference, frame: _Frame, band: tuple | None, ds: np.ndarray,
                           stride: int = 1) -> np.ndarray:
        """(M, 3) zero-mean normalised correlations (-1..1) of the reference's near-ground samples with the
        frame's band-passed grey image ``band`` (:meth:`_band_pass`) at where each offset ``ds[m]`` (M, 6; rad, m)
        puts them, over the samples that land on the frame's static structure: over all of them (column 0),
        and over those nearer than the samples' median depth left and right of the image's middle (columns 1,
        2); NaN where fewer than ``ground_check_min_samples`` (a quarter of it for a side) land. ``stride``: every
        this many samples only (a cheaper, coarser look, with the same need of samples)."""
        ds = np.asarray(ds, np.float64).reshape(-1, 6)
        out = np.full((len(ds), 3), np.nan)
        need = self.config.ground_check_min_samples
        values, side = ref.ground_values[::stride], ref.ground_side[::stride]
        if band is None or frame.mask is None or len(ref.ground_values) < need:
            return out
        need = need / stride  # the thinned samples stand for stride times as many
        p = self._ground_sample_pixels(ref, ds, frame.scale, stride)
        valid = self._inside_band(p, band)
        p = np.where(valid[..., None], p, 0.0).astype(np.float32)
        valid &= frame.mask[np.rint(p[..., 1]).astype(np.int64), np.rint(p[..., 0]).astype(np.int64)] > 0
        cur = self._band_at(band, p[..., 0], p[..., 1])
        return self._side_correlations(values, cur, valid, side, need)

    @staticmethod
    def _ground_sample_pixels(ref: _Reference, ds: np.ndarray, scale: float, stride: int = 1) -> np.ndarray:
        """(M, S, 2) processing pixels where each offset ``ds[m]`` (M, 6; rad, m) puts the reference's
        near-ground samples (every ``stride``-th), at processing ``scale``."""
        p = _project(_camera_rotations(ds, ref.T), ds[:, 3:], ref.ground_rays[::stride],
                     ref.ground_inv_depth[::stride], ref.K)
        return (p + 0.5) * scale - 0.5

    @staticmethod
    def _inside_band(p: np.ndarray, band: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """(...,) which processing pixels ``p`` (..., 2) are finite and inside the band-passed image."""
        hp, wp = band[0].shape
        with np.errstate(invalid="ignore"):
            return (np.isfinite(p).all(axis=-1) & (p[..., 0] >= 0) & (p[..., 0] <= wp - 1)
                    & (p[..., 1] >= 0) & (p[..., 1] <= hp - 1))

    @staticmethod
    def _side_correlations(values: np.ndarray, cur: np.ndarray, valid: np.ndarray, side: np.ndarray,
                           need: float) -> np.ndarray:
        """(M, 3) zero-mean normalised correlations of the samples' ``values`` (S,) with ``cur`` (M, S) over the
        ``valid`` (M, S) ones: all of them, then the nearer half's left and right (``side`` (S,) 0 / 1); NaN
        where fewer than ``need`` (a quarter of it for a side) are valid."""
        out = np.full((len(cur), 3), np.nan)
        groups = [np.ones(len(values), bool), side == 0, side == 1]
        for k, (group, least) in enumerate(zip(groups, [need, need / 4, need / 4])):
            v = valid & group[None, :]
            n = v.sum(axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                a = np.where(v, values[None, :], 0.0)
                b = np.where(v, cur, 0.0)
                a = np.where(v, a - (a.sum(axis=1) / n)[:, None], 0.0)
                b = np.where(v, b - (b.sum(axis=1) / n)[:, None], 0.0)
                ncc = (a * b).sum(axis=1) / np.sqrt((a * a).sum(axis=1) * (b * b).sum(axis=1))
            out[:, k] = np.where((n >= least) & np.isfinite(ncc), ncc, np.nan)
        return out

    @staticmethod
    def _ground_prefers(scores: np.ndarray, over: np.ndarray, every_side: bool = True, least: float = -1.0,
                        blind: np.ndarray | None = None) -> bool:
        """Whether the near ground aligns better under one explanation than under another.

        Args:
            scores, over: (3,) alignments under each (a row of :meth:`_ground_alignments`: whole ground, nearer
                half's left, right; -1..1, NaN where too few samples land).
            every_side: the whole ground and both sides must be seen under both (the search's hypotheses);
                False: the whole ground and at least one side (a switch from the held explanation); a side
                that neither explanation aligns to ``least`` counts as unseen there (its road shows no usable
                texture, or something covers it under both: it cannot refuse a switch that the whole ground
                and the other side support, and it cannot support one).
            least: ``scores`` must reach this on every column compared (the ground is seen under it).
            blind: (2,) with ``every_side`` False, the sides whose road looks the same under both explanations
                (:meth:`_sides_blind`: lane lines along the displacement): they neither support nor refuse
                the switch, and where every side seen is blind the whole ground decides alone.

        True when ``scores`` is higher on every column seen under both. The nearer ground is what tells a
        translation from a rotation (the farther half moves alike under the two); both sides must agree, so a
        building face among the samples (its ray meets the ground behind it) or a local occluder on one side
        does not decide. A near ground covered by something the masks missed (a truncated truck across the
        bottom of the image) aligns under neither explanation; one of them may come out higher over the whole
        ground by chance, but not on both sides, and a switch waits for a frame that shows the road."""
        seen = np.isfinite(scores) & np.isfinite(over)
        only_blind = False
        if not every_side:
            with np.errstate(invalid="ignore"):
                seen[1:] &= np.fmax(scores, over)[1:] >= least
            if blind is not None:
                blind = np.asarray(blind, bool) & seen[1:]
                seen[1:] &= ~blind
                only_blind = bool(blind.any()) and not seen[1:].any()
        if not (seen.all() if every_side else seen[0] and (seen[1:].any() or only_blind)):
            return False
        return bool(np.all(scores[seen] > over[seen]) and np.all(scores[seen] >= least))

    def _sides_blind(self, ref: _Reference, d: np.ndarray, other: np.ndarray) -> np.ndarray:
        """(2,) whether each side of the reference's nearer ground (left, right) looks the same under the
        offsets ``d`` and ``other`` (6,; rad, m): its band-passed samples correlate with the reference's own
        band-passed image displaced by the pixels between where the two put them at
        ``ground_check_blind_correlation`` or more. Road texture that runs along the displacement (lane lines
        under a forward move) correlates with itself however far it slides, so that side cannot tell the two
        apart; NaN correlations (too few samples inside the image) are not blind."""
        cfg = self.config
        band = self._band_pass(ref.frame.gray)
        if band is None or not len(ref.ground_values):
            return np.zeros(2, bool)
        ds = np.stack([np.zeros(6), np.asarray(d, np.float64), np.asarray(other, np.float64)])
        p = self._ground_sample_pixels(ref, ds, ref.frame.scale)
        moved = (p[0] + (p[2] - p[1]))[None]  # (1, S, 2) where the reference's texture comes to lie, read under d
        valid = self._inside_band(moved, band)
        moved = np.where(valid[..., None], moved, 0.0)
        cur = self._band_at(band, moved[..., 0], moved[..., 1])
        sides = self._side_correlations(ref.ground_values, cur, valid, ref.ground_side,
                                        cfg.ground_check_min_samples)[0, 1:]
        with np.errstate(invalid="ignore"):
            return sides >= cfg.ground_check_blind_correlation

    def _ground_candidates(self, ref: _Reference) -> np.ndarray:
        """(M, 6) offsets from the held explanation: each confused pair's translation moved by every
        ``reacquire_steps_m`` both ways, the rotation keeping the far structure in place."""
        moves = [(ri, ti, sign, "far") for ri, ti in self._CONFUSED_PAIRS for sign in (1.0, -1.0)]
        return np.concatenate([self._pair_candidates(self._last_d, moves, step, ref.corner_rays, ref.corner_inv_depth,
                                                     ref.K, ref.T)
                               for step in self.config.reacquire_steps_m])

    def _warped_near_tracks(self, ref: _Reference, frame: _Frame, d: np.ndarray, corners: np.ndarray,
                            backward: bool) -> tuple[np.ndarray, np.ndarray]:
        """LK of the reference ``corners`` (indices) from the reference warped onto ``frame`` by the ground plane
        under the offset ``d``, started where ``d`` puts them (full resolution): (corner indices, input pixels)
        of those that land within the RANSAC threshold of that start (and pass the forward-backward check with
        ``backward``), on static structure of the frame."""
        cfg = self.config
        s = frame.scale
        empty = (np.zeros(0, np.int64), np.zeros((0, 2)))
        if len(corners) < 4 or frame.gray is None or ref.frame.gray is None or ref.frame.gray.shape != frame.gray.shape:
            return empty
        pred = self._model_pixels(ref, d)[corners]
        fin = np.isfinite(pred).all(axis=1)
        if fin.sum() < 4:
            return empty
        src = ((ref.corners[corners[fin]] + 0.5) * s - 0.5).astype(np.float32)
        dst = ((pred[fin] + 0.5) * s - 0.5).astype(np.float32)
        plane, _ = cv2.findHomography(src, dst, 0)  # the near-ground corners lie on the ground: exact
        if plane is None or not np.all(np.isfinite(plane)):
            return empty
        hp, wp = frame.gray.shape
        warped = cv2.warpPerspective(ref.frame.gray, plane, (wp, hp), flags=cv2.INTER_LINEAR)
        win = (cfg.lk_window_px, cfg.lk_window_px)
        crit = self._lk_criteria()
        p1, st, _ = cv2.calcOpticalFlowPyrLK(warped, frame.gray, dst, dst.copy(), winSize=win, maxLevel=0,
                                             criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        if p1 is None:
            return empty
        ok = ((st.ravel() == 1) & (np.linalg.norm(p1 - dst, axis=1) < cfg.ransac_threshold_px)
              & _on_static_structure(frame, p1))
        if backward:
            ok &= self._backward_errors(warped, frame, dst, p1, ok, 0) < cfg.lk_fb_max_px
        return corners[fin][ok], (p1[ok].astype(np.float64) + 0.5) / s - 0.5

    def _held_on_tracks(self, hold, rays, inv_depth, p_cur, use, K, T_ref, huber, inl_thr, gain, whitening=None):
        """The held explanation refined alone under its prior ``hold`` (see :meth:`_gauss_newton`; None: not
        tried): (the fit or None, whether to keep it without a search). It is kept while it explains
        ``hold_keep_share`` of the share of the tracks it explained when the full search chose it: the camera
        has not moved in a way the images show."""
        if hold is None or self._held_share is None:
            return None, False
        fit = self._refine(hold[0].copy(), rays, inv_depth, p_cur, use, K, T_ref, huber, inl_thr, gain, hold=hold,
                           whitening=whitening)
        if isinstance(fit, str):
            return None, False
        self.last_hypotheses.append(("held on tracks", fit[3], fit[0].copy()))
        return fit, fit[3] >= self.config.hold_keep_share * self._held_share * len(p_cur)

    def _search(self, seed, use, rays, inv_depth, p_cur, p_ref_used, K, T_ref, huber, inl_thr, gain, thr,
                held_fit=None, extra_starts=(), align=None, whitening=None):
        """The full search of one frame's explanation: the hypotheses (rotation seed, near ground, held) refined
        and judged by their support, the line search between the two best, the pair search where they
        disagree; ``held_fit`` (:meth:`_held_on_tracks`'s) is judged among them as the held explanation;
        ``extra_starts``: (name, offset) more hypotheses, each refined on the features it explains itself.
        ``align``: offset -> how well it aligns the reference's near ground with the frame (``ground_check``):
        among hypotheses that disagree (beyond ``track_seed_deg`` / ``track_seed_m``) the best aligned wins,
        not the best supported: features of unknown depth (far structure, walls, poles) cannot tell a
        sideways move from a yaw, the road near the camera can. ``whitening``: (N, 2, 2) or None, the fits'
        per-feature residual whitening (:meth:`_aperture_whitening`).
        (best fit or None, the failure status when None)."""
        cfg = self.config
        starts = [("seed", np.concatenate([seed, np.zeros(3)]), use)]
        if cfg.ground_hypothesis:
            # the ground plane: the dominant plane among the features whose reference ray meets the ground
            # near the camera (not only the first homography's inliers, which a height change moves off it)
            near = np.nonzero(np.isfinite(p_cur[:, 0]) & (inv_depth >= 1.0 / cfg.near_ground_m))[0]
            if len(near) >= max(cfg.min_inliers, 12):
                Hg, mg = cv2.findHomography(p_ref_used[near], p_cur[near], cv2.RANSAC, thr,
                                            maxIters=cfg.ransac_max_iters, confidence=cfg.ransac_confidence)
                if Hg is not None and mg is not None and mg.sum() >= cfg.min_inliers:
                    ground_use = np.zeros(len(p_cur), bool)
                    ground_use[near[mg.ravel().astype(bool)]] = True
                    held_rot = self._last_d[:3] if self._last_d is not None else np.zeros(3)
                    starts.append(("ground", np.concatenate([held_rot, np.zeros(3)]), ground_use))
                    if align is not None and np.abs(held_rot).max() > math.radians(cfg.track_seed_deg):
                        # a held rotation may be the confusion itself (a sideways step read as yaw): the
                        # reference's rotation too, which only the near ground's alignment can judge
                        starts.append(("ground at the reference rotation", np.zeros(6), ground_use))
        if cfg.hold_explanation and self._last_d is not None:
            # judged on the features it explains itself, not on the homography's inliers (on those it can only
            # converge to the seed's explanation, and a re-seed would flip it)
            with np.errstate(invalid="ignore"):
                near_held = np.linalg.norm(self.predict_pixels(self._last_d, rays, inv_depth, K, T_ref) - p_cur,
                                           axis=1) < thr
            starts.append(("held", self._last_d.copy(), near_held if near_held.sum() >= cfg.min_inliers else use))
        for name, d0 in extra_starts:
            with np.errstate(invalid="ignore"):
                near_d0 = np.linalg.norm(self.predict_pixels(d0, rays, inv_depth, K, T_ref) - p_cur, axis=1) < thr
            if near_d0.sum() >= cfg.min_inliers:
                starts.append((name, np.asarray(d0, np.float64).copy(), near_d0))
        best, failure = None, "degenerate"
        fits = []
        for name, d0, use0 in starts:
            fit = self._refine(d0, rays, inv_depth, p_cur, use0, K, T_ref, huber, inl_thr,
                               gain, hold_rotation_first=name.startswith("ground"), whitening=whitening)
            if isinstance(fit, str):
                if name == "seed":
                    failure = fit
                continue
            fits.append((name, fit))
        if held_fit is not None:
            fits.append(("held on tracks", held_fit))
        if len(fits) > 1:
            # The hypotheses differ along the direction the images confuse (rotation vs translation): search
            # the line through the two best supported for the best supported point and refine from there.
            ranked = sorted(fits, key=lambda f: -f[1][3])
            d1, d2 = ranked[0][1][0], ranked[1][1][0]
            if np.abs(d1 - d2).max() > 1e-6:
                line = [d1 + a * (d2 - d1) for a in cfg.line_search]
                scores = self._supports(np.stack(line), rays, inv_depth, p_cur, K, T_ref, inl_thr)
                x = line[int(np.argmax(scores))]
                if scores.max() > ranked[0][1][3]:
                    fit = self._refine(x, rays, inv_depth, p_cur, np.ones(len(p_cur), bool) & np.isfinite(p_cur[:, 0]),
                                       K, T_ref, huber, inl_thr, gain, whitening=whitening)
                    if not isinstance(fit, str):
                        fits.append(("line", fit))
        for name, fit in fits:
            support = fit[3]
            if fit is not held_fit:  # already listed
                self.last_hypotheses.append((name, support, fit[0].copy()))
            if best is None or support > best[3] * (1.0 + cfg.switch_margin):
                best = fit
            elif name.startswith("held") and support >= best[3] * (1.0 - cfg.switch_margin):
                best = fit  # the held explanation stays unless another is clearly better supported
        if best is not None and cfg.pair_search and len(fits) > 1:
            spread = np.ptp(np.stack([f[0] for _, f in fits]), axis=0)
            if spread[:3].max() > math.radians(cfg.pair_search_trigger_deg) or spread[3:].max() > cfg.pair_search_trigger_m:
                steps = cfg.pair_search_steps_m
                if held_fit is not None:
                    steps = tuple(m for m in steps if m <= cfg.pair_search_tracked_m)
                x = self._pair_search(best[0], rays, inv_depth, p_cur, K, T_ref, inl_thr, best[3], steps)
                if x is not None:
                    fit = self._polish(x, rays, inv_depth, p_cur, K, T_ref, huber, inl_thr, whitening)
                    if not isinstance(fit, str):
                        self.last_hypotheses.append(("pairs", fit[3], fit[0].copy()))
                        if fit[3] > best[3]:
                            best = fit
                        fits.append(("pairs", fit))
        if align is not None and best is not None and len(fits) > 1:
            # only the rivals that put the near ground elsewhere than the best supported does: where they move
            # it alike, its alignment cannot tell them apart and would pick on noise
            rivals = [f for _, f in fits if f is not best and f[1].sum() >= cfg.min_inliers]
            shifts = self._ground_shifts_px(best[0], np.stack([f[0] for f in rivals])) if rivals else np.zeros(0)
            rivals = [f for f, shift in zip(rivals, shifts) if shift >= cfg.ground_check_min_shift_px]
            if rivals:
                scores = align(np.stack([best[0]] + [f[0] for f in rivals]))
                better = [i for i in range(1, len(scores)) if self._ground_prefers(scores[i], scores[0])]
                if better:
                    best = rivals[max(better, key=lambda i: scores[i, 0]) - 1]
        return best, failure

    def _refine(self, d, rays, inv_depth_ground, p_cur, use, K, T_ref, huber, inl_thr, gain,
                hold_rotation_first: bool = False, hold: tuple[np.ndarray, np.ndarray] | None = None,
                whitening: np.ndarray | None = None):
        """Rounds of (robust fit, free depths, inlier re-selection) from ``d`` on the features ``use``:
        (offset, inliers, inverse depths, support) or the failure status. ``support``: features (of all the
        candidates) that the offset explains within ``inl_thr`` with a physical depth (on the reference ray, no
        farther than the ground): the count every hypothesis of one frame is judged by. ``hold``: the prior of
        :meth:`_gauss_newton` on every round, and ``whitening`` its per-feature whitening (N, 2, 2)."""
        cfg = self.config
        inv_depth = inv_depth_ground
        for _round in range(cfg.rounds + int(hold_rotation_first)):
            weights = self._depth_weights(inv_depth, inv_depth_ground)
            d, cov, ok = self._gauss_newton(d, rays[use], inv_depth[use], p_cur[use], K, T_ref, huber,
                                            hold_rotation_first and _round == 0, hold,
                                            None if weights is None else weights[use],
                                            None if whitening is None else whitening[use])
            if not ok:
                return "degenerate"
            if cfg.free_depth:
                inv_depth = self._free_depth(d, rays, inv_depth_ground, p_cur, K, T_ref, gain)
            residual = np.linalg.norm(self.predict_pixels(d, rays, inv_depth, K, T_ref) - p_cur, axis=1)
            new_use = np.isfinite(residual) & (residual < inl_thr)
            if new_use.sum() < cfg.min_inliers:
                return "too_few_inliers"
            if np.array_equal(new_use, use):
                break
            use = new_use
        return d, use, inv_depth, self._support(d, rays, inv_depth_ground, p_cur, K, T_ref, inl_thr)

    def _depth_weights(self, inv_depth: np.ndarray, inv_depth_ground: np.ndarray) -> np.ndarray | None:
        """(N,) the fit's weight of each feature: ``freed_support`` for a feature below the horizon lifted off
        the ground (its depth is not the ground's), 1 otherwise, as :meth:`_support` counts them: a fit that
        counts them fully drifts to the explanation that frees the most ground (a sideways step read as yaw with
        the near ground lifted), away from the best supported one. None when ``depth_weights`` is off."""
        if not self.config.depth_weights:
            return None
        return np.where((inv_depth_ground > 0) & (inv_depth != inv_depth_ground), self.config.freed_support, 1.0)

    #: The pairs :meth:`_pair_search` moves together: (rotation index, translation index).
    _CONFUSED_PAIRS = ((1, 5), (2, 4), (0, 3))

    def _pair_search(self, d, rays, inv_depth_ground, p_cur, K, T_ref, thr, score,
                     steps_m: tuple[float, ...] | None = None):
        """Coordinate search of :meth:`_support` over the pairs the images confuse (pitch with height, yaw with
        sideways, roll with forward: a rotation and the translation whose near-ground parallax it mimics),
        from ``d``, with the translation steps ``steps_m`` (default ``pair_search_steps_m``), coarse to fine; the
        best supported offset, or None when nothing beats ``score``.

        The moves of a sweep are tried in order and the first that improves the support is taken, the rest
        then starting from it; the candidates of a sweep are evaluated together (:meth:`_supports`), from the
        first move not yet tried to the end, which gives the same search as trying them one by one."""
        best, best_s = d.copy(), score
        moves = [(ri, ti, sign, keep) for ri, ti in self._CONFUSED_PAIRS for sign in (1.0, -1.0)
                 for keep in (None, "far", "near")]
        for scale_m in self.config.pair_search_steps_m if steps_m is None else steps_m:
            improved = True
            while improved:
                improved = False
                k = 0
                while k < len(moves):
                    cands = self._pair_candidates(best, moves[k:], scale_m, rays, inv_depth_ground, K, T_ref)
                    sc = self._supports(cands, rays, inv_depth_ground, p_cur, K, T_ref, thr)
                    better = np.nonzero(sc > best_s + 1e-6)[0]
                    if len(better) == 0:
                        break
                    j = int(better[0])
                    best, best_s, improved = cands[j].copy(), float(sc[j]), True
                    k += j + 1
        return best if best_s > score else None

    def _pair_candidates(self, d, moves, step_m, rays, w0, K, T_ref) -> np.ndarray:
        """(M, 6) the offsets of ``moves`` ((rotation index, translation index, sign, keep)) from ``d``: the
        translation moved by ``sign * step_m`` and, with ``keep``, the rotation that keeps the far structure
        (``"far"``) or the near ground (``"near"``) in place (:meth:`_compensating_rotations`)."""
        x = np.repeat(d[None, :], len(moves), axis=0)
        for i, (_, ti, sign, _) in enumerate(moves):
            x[i, ti] += sign * step_m
        for keep in ("far", "near"):
            rows = [i for i, m in enumerate(moves) if m[3] == keep]
            if rows:
                ri = np.array([moves[i][0] for i in rows])
                x[rows, ri] += self._compensating_rotations(d, x[rows], ri, rays, w0, K, T_ref, keep)
        return x

    def _polish(self, d, rays, w0, p_cur, K, T_ref, huber, thr, whitening=None):
        """One robust fit from ``d`` on the features it explains, each at the depth :meth:`_support` gives it
        (the ground's or its freed one): (offset, inliers, inverse depths, support) or a failure status."""
        cfg = self.config
        w_free = self._free_depth(d, rays, w0, p_cur, K, T_ref, 0.0) if cfg.free_depth else w0
        r0 = np.linalg.norm(self.predict_pixels(d, rays, w0, K, T_ref) - p_cur, axis=1)
        r1 = np.linalg.norm(self.predict_pixels(d, rays, w_free, K, T_ref) - p_cur, axis=1)
        q0 = 1.0 - (np.minimum(np.nan_to_num(r0, nan=thr), thr) / thr) ** 2
        q1 = 1.0 - (np.minimum(np.nan_to_num(r1, nan=thr), thr) / thr) ** 2
        q1 = np.where(w0 > 0, cfg.freed_support * q1, q1)
        w = np.where(q1 > q0, w_free, w0)
        use = np.minimum(np.nan_to_num(np.where(q1 > q0, r1, r0), nan=np.inf), np.inf) < thr
        if use.sum() < cfg.min_inliers:
            return "too_few_inliers"
        x, cov, ok = self._gauss_newton(d, rays[use], w[use], p_cur[use], K, T_ref, huber,
                                        whitening=None if whitening is None else whitening[use])
        if not ok:
            return "degenerate"
        return x, use, w, self._support(x, rays, w0, p_cur, K, T_ref, thr)

    def _compensating_rotations(self, d_old, d_new, ri, rays, w0, K, T_ref, keep: str) -> np.ndarray:
        """(M,) the change of rotation ``ri[m]`` that best restores, for the features at infinity or far away
        (``keep="far"``) or on the near ground (``"near"``), the pixels they had under ``d_old`` (6,) after the
        translation changed to ``d_new[m]``'s (M, 6) (least squares)."""
        far = (w0 < 1.0 / 80.0) if keep == "far" else (w0 >= 1.0 / self.config.near_ground_m)
        if far.sum() < 6:
            return np.zeros(len(d_new))
        p_old = self.predict_pixels(d_old, rays[far], w0[far], K, T_ref)
        pred, jac = _project_with_jacobian(d_new, rays[far], w0[far], K, T_ref)
        r = pred - p_old[None]  # (M, N, 2)
        j = jac[np.arange(len(d_new)), :, :, ri]  # (M, N, 2)
        ok = np.isfinite(r) & np.isfinite(j)
        r, j = np.where(ok, r, 0.0), np.where(ok, j, 0.0)
        den = (j * j).sum(axis=(1, 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(den > 0, -(j * r).sum(axis=(1, 2)) / den, 0.0)

    def _support(self, d, rays, inv_depth_ground, p_cur, K, T_ref, thr) -> float:
        """How well the offset ``d`` explains the features: per feature the truncated quadratic score
        ``1 - min(r, thr)^2 / thr^2`` of its residual ``r`` at the reference depth (the ground below the horizon,
        infinity above it), or of its residual at its best physical depth (on its reference ray, no farther than
        the ground) times ``freed_support`` where that depth is not the ground's below the horizon. Above the
        horizon the reference depth is a guess and a feature's depth is free; below it most features are the
        ground, and an explanation that needs them lifted off it is weaker: without that, a translation with
        freed depths explains any rotation (and the reverse with a rotation seed, the off-ground structure at
        infinity explains a height change as pitch)."""
        return float(self._supports(np.asarray(d, np.float64)[None, :], rays, inv_depth_ground, p_cur, K, T_ref,
                                    thr)[0])

    def _supports(self, d, rays, inv_depth_ground, p_cur, K, T_ref, thr) -> np.ndarray:
        """(M,) :meth:`_support` of each offset of ``d`` (M, 6), evaluated together."""
        terms = _ray_terms(_camera_rotations(d, T_ref), d[:, 3:], rays, K)

        def score(w):
            r = np.linalg.norm(_pixels_from_terms(terms, w) - p_cur[None], axis=-1)
            r = np.where(np.isfinite(r), np.minimum(r, thr), thr)
            return 1.0 - (r / thr) ** 2

        s0 = score(inv_depth_ground)
        if not self.config.free_depth:
            return s0.sum(axis=-1)
        s1 = score(self._free_depths(d, rays, inv_depth_ground, p_cur, K, T_ref, 0.0, terms))
        s1 = np.where(inv_depth_ground > 0, self.config.freed_support * s1, s1)
        return np.maximum(s0, s1).sum(axis=-1)

    def _descriptor_fit_is_weak(self, ref: _Reference, frame: _Frame, thr: float) -> bool:
        """Whether the descriptors alone fail this frame (too few features, matches or RANSAC inliers)."""
        cfg = self.config
        if len(frame.points) < cfg.min_features or frame.descriptors is None:
            return True
        ref_idx, cur_idx = self._match(ref.frame.descriptors, frame.descriptors)
        if len(ref_idx) < max(cfg.min_matches, 8):
            return True
        H, mask = cv2.findHomography(ref.frame.points[ref_idx], frame.points[cur_idx], cv2.RANSAC, thr,
                                     maxIters=cfg.ransac_max_iters, confidence=cfg.ransac_confidence)
        return H is None or mask is None or int(mask.sum()) < cfg.min_inliers

    def _fallback_tracks(self, ref: _Reference, frame: _Frame, thr: float):
        """LK tracks of the reference corners seeded by the last ok frame's homography (identity before one)
        over a deeper pyramid, their RANSAC homography, the corners tracked again from it at full resolution,
        and the RANSAC homography of those: (H, share of tracks within ``thr`` of it, tracks) or None."""
        cfg = self.config
        seed_H = self._last_H if self._last_H is not None else np.eye(3)
        coarse = self._track(ref, frame, seed_H, levels=max(cfg.lk_levels, cfg.fallback_lk_levels))
        found = self._tracks_homography(ref, coarse, thr, cfg.fallback_seed_inliers)
        if found is None:
            return None
        tracks = self._track(ref, frame, found[0], levels=cfg.fallback_refine_levels)
        found = self._tracks_homography(ref, tracks, thr, cfg.min_inliers)
        if found is None:
            return None
        H, mask = found
        return H, float(mask.mean()), tracks

    def _tracks_homography(self, ref: _Reference, tracks, thr: float, min_inliers: int):
        """The RANSAC homography from the reference corners to their ``tracks`` (index, input pixels) and its
        inlier mask, or None when it has fewer than ``min_inliers`` inliers (or is not finite)."""
        cfg = self.config
        if tracks is None or len(tracks[0]) < max(min_inliers, 4):
            return None
        idx, p_cur = tracks
        H, mask = cv2.findHomography(ref.corners[idx], p_cur, cv2.RANSAC, thr, maxIters=cfg.ransac_max_iters,
                                     confidence=cfg.ransac_confidence)
        if H is None or mask is None or int(mask.sum()) < min_inliers or not np.all(np.isfinite(H)):
            return None
        return H, mask.ravel().astype(bool)

    def _agrees_with_last(self, offset: np.ndarray) -> bool:
        """Whether ``offset`` (display units) is within the seed tolerances of the last ok frame's offset."""
        if self._last_offset is None:
            return False
        cfg = self.config
        tol = np.array([cfg.track_seed_deg] * 3 + [cfg.track_seed_m] * 3)
        diff = np.abs(offset - self._last_offset)
        return bool(np.all(np.where(np.isfinite(diff), diff <= tol, True)))

    def _tracks_agreeing_with(self, ref: _Reference, frame: _Frame, seed_H: np.ndarray, agreement: float
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """LK tracks seeded by ``seed_H`` (as :meth:`_track`), or by the last ok frame's explanation
        (``track_with_model``), and which of them stay within the RANSAC threshold of that seed; None when fewer
        do than ``track_min_agreement`` of the share ``agreement`` they had when it was made (the camera moved
        since: the descriptors must re-seed)."""
        cfg = self.config
        seeds = self._explanation_pixels(ref)
        tracks = self._track(ref, frame, seed_H, seeds, levels=cfg.tracked_lk_levels if seeds is not None else None)
        if tracks is None or len(tracks[0]) < 2 * cfg.min_inliers:
            return None
        idx, p_cur = tracks
        close = self._close_to_seed(ref, idx, p_cur, seed_H, seeds, cfg.ransac_threshold_px / frame.scale)
        if close.sum() < max(2 * cfg.min_inliers, cfg.track_min_agreement * agreement * len(idx)):
            return None
        return idx, p_cur, close

    def _model_pixels(self, ref: _Reference, d: np.ndarray) -> np.ndarray:
        """(M, 2) input pixels of every reference corner under the offset ``d`` (rad, m), each at its ground depth
        (infinity above the horizon); NaN behind the camera."""
        return self.predict_pixels(d, ref.corner_rays, ref.corner_inv_depth, ref.K, ref.T)

    def _explanation_pixels(self, ref: _Reference) -> np.ndarray | None:
        """:meth:`_model_pixels` under the last ok frame's explanation: where ``track_with_model`` seeds the
        tracks; None when it is off or there is no explanation yet."""
        if not self.config.track_with_model or self._last_d is None:
            return None
        return self._model_pixels(ref, self._last_d)

    @staticmethod
    def _close_to_seed(ref: _Reference, idx: np.ndarray, p_cur: np.ndarray, H: np.ndarray,
                       seeds: np.ndarray | None, thr: float) -> np.ndarray:
        """(N,) which tracks (reference corners ``idx`` at ``p_cur``) are within ``thr`` of where the seed put
        them: ``seeds[idx]``, or the homography ``H``'s image of the corner without seeds."""
        p_seed = seeds[idx] if seeds is not None else cv2.perspectiveTransform(ref.corners[idx][None], H)[0]
        with np.errstate(invalid="ignore"):
            return np.linalg.norm(p_seed - p_cur, axis=1) < thr

    # ------------------------------------------------------------------ features

    def _detector(self):
        n = self.config.max_features
        if self._feature == "sift":
            return cv2.SIFT_create(nfeatures=n, contrastThreshold=self.config.sift_contrast)
        if self._feature == "akaze":
            return cv2.AKAZE_create()
        return cv2.ORB_create(nfeatures=n, scaleFactor=1.2, nlevels=8, fastThreshold=10)

    def static_mask(self, size_proc: tuple[int, int], scale: float, K: np.ndarray, T: np.ndarray,
                     boxes_2d: np.ndarray | None) -> np.ndarray:
        """uint8 mask at processing scale: 255 on static structure (below the sky line, outside padded boxes)."""
        cfg = self.config
        wp, hp = size_proc
        key = (wp, hp, scale, K.tobytes(), T.tobytes())
        if self._sky_cache is None or self._sky_cache[0] != key:  # the same for every frame of one calibration
            # Ego z of the unit ray of each pixel: sin(elevation). Linear in (u, v) before normalisation.
            u_in = (np.arange(wp, dtype=np.float64) + 0.5) / scale - 0.5
            v_in = (np.arange(hp, dtype=np.float64) + 0.5) / scale - 0.5
            m = T[:3, :3].T @ np.linalg.inv(K)  # pixel (u, v, 1) -> ego ray
            rx = (m[:, 0][:, None, None] * u_in[None, None, :] + m[:, 1][:, None, None] * v_in[None, :, None]
                  + m[:, 2][:, None, None])
            elevation = np.arcsin(np.clip(rx[2] / np.linalg.norm(rx, axis=0), -1.0, 1.0))
            self._sky_cache = (key, np.where(elevation < math.radians(cfg.sky_margin_deg), 255, 0).astype(np.uint8))
        mask = self._sky_cache[1].copy()
        if boxes_2d is not None and len(boxes_2d):
            boxes = np.asarray(boxes_2d, np.float64).reshape(-1, 4)
            pad_u = cfg.box_padding_px + cfg.box_padding_frac * (boxes[:, 2] - boxes[:, 0])
            pad_v = cfg.box_padding_px + cfg.box_padding_frac * (boxes[:, 3] - boxes[:, 1])
            for (x1, y1, x2, y2), pu, pv in zip(boxes, pad_u, pad_v):
                if not np.all(np.isfinite([x1, y1, x2, y2])):
                    continue
                a = (int(math.floor((x1 - pu) * scale)), int(math.floor((y1 - pv) * scale)))
                b = (int(math.ceil((x2 + pu) * scale)), int(math.ceil((y2 + pv) * scale)))
                cv2.rectangle(mask, a, b, 0, thickness=-1)
        return mask

    def _features(self, image: np.ndarray, K: np.ndarray, T: np.ndarray, boxes_2d: np.ndarray | None) -> _Frame:
        """Grey image, static mask, texture, keypoints and descriptors of one frame."""
        return self._describe(self._prepare(image, K, T, boxes_2d))

    def _prepare(self, image: np.ndarray, K: np.ndarray, T: np.ndarray, boxes_2d: np.ndarray | None) -> _Frame:
        """Grey image, static mask and texture of one frame (no keypoints yet; no grey image without texture)."""
        height, width = image.shape[:2]
        scale = min(1.0, self.config.max_image_side / max(width, height))
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        if scale < 1.0:
            size_proc = (max(16, int(round(width * scale))), max(16, int(round(height * scale))))
            gray = cv2.resize(gray, size_proc, interpolation=cv2.INTER_AREA)
            scale = size_proc[0] / width
        else:
            size_proc = (width, height)
        mask = self.static_mask(size_proc, scale, K, T, boxes_2d)
        if self.config.blur_sigma_px > 0:
            gray = cv2.GaussianBlur(gray, (0, 0), self.config.blur_sigma_px)
        inside = mask > 0
        if not inside.any():
            return _Frame(np.zeros((0, 2)), None, 0.0, scale, (width, height))
        lap = cv2.Laplacian(gray, cv2.CV_32F, ksize=3)
        texture = float(np.abs(lap)[inside].mean())
        if texture < self.config.min_texture:
            return _Frame(np.zeros((0, 2)), None, texture, scale, (width, height))
        return _Frame(np.zeros((0, 2)), None, texture, scale, (width, height), gray, mask)

    def _describe(self, frame: _Frame) -> _Frame:
        """``frame`` with the keypoints and descriptors of its static mask (unchanged without a grey image)."""
        if frame.gray is None:
            return frame
        self.described_frames += 1
        keypoints, descriptors = self._detector().detectAndCompute(frame.gray, frame.mask)
        if not keypoints or descriptors is None:
            return frame
        pts = np.array([kp.pt for kp in keypoints], np.float64)
        pts = (pts + 0.5) / frame.scale - 0.5  # processing pixel -> input pixel (pixel-centre convention)
        return dataclasses.replace(frame, points=pts, descriptors=descriptors)

    def _corners(self, frame: _Frame) -> np.ndarray:
        """Shi-Tomasi corners of a frame's static mask, input pixels ((0, 2) when tracking is off)."""
        cfg = self.config
        if not cfg.refine_lk or frame.gray is None:
            return np.zeros((0, 2))
        pts = cv2.goodFeaturesToTrack(frame.gray, cfg.lk_corners, cfg.lk_corner_quality, cfg.lk_min_distance_px,
                                      mask=frame.mask, blockSize=5)
        if pts is None:
            return np.zeros((0, 2))
        return (pts.reshape(-1, 2).astype(np.float64) + 0.5) / frame.scale - 0.5

    def _aperture_whitening(self, frame: _Frame, corners: np.ndarray) -> np.ndarray | None:
        """(M, 2, 2) per corner (input pixels (M, 2)) the whitening of its track residual: the square root of the
        structure tensor of its LK window in ``frame``'s grey image, scaled to 1 along the strongest direction and
        to ``sqrt(max(ratio, aperture_min_ratio))`` along the weakest (ratio: weakest over strongest eigenvalue).
        LK's error covariance is the noise over that tensor, so this weighs each direction of a track by what the
        window tells about it. None when ``aperture_weights`` is off or there is no grey image."""
        cfg = self.config
        if not cfg.aperture_weights or frame.gray is None or len(corners) == 0:
            return None
        g = frame.gray.astype(np.float32)
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
        win = (cfg.lk_window_px, cfg.lk_window_px)
        sums = [cv2.boxFilter(a, cv2.CV_32F, win, normalize=False) for a in (gx * gx, gx * gy, gy * gy)]
        h, w = g.shape
        p = np.rint((corners + 0.5) * frame.scale - 0.5).astype(np.int64)
        col, row = np.clip(p[:, 0], 0, w - 1), np.clip(p[:, 1], 0, h - 1)
        tensor = np.empty((len(corners), 2, 2))
        tensor[:, 0, 0] = sums[0][row, col]
        tensor[:, 0, 1] = tensor[:, 1, 0] = sums[1][row, col]
        tensor[:, 1, 1] = sums[2][row, col]
        values, vectors = np.linalg.eigh(tensor)  # ascending
        strongest = np.maximum(values[:, 1], 1e-12)
        scale = np.stack([np.sqrt(np.clip(values[:, 0] / strongest, cfg.aperture_min_ratio, 1.0)),
                          np.ones(len(corners))], axis=1)
        return np.einsum("nij,nj,nkj->nik", vectors, scale, vectors)

    def _track(self, ref: _Reference, frame: _Frame, H: np.ndarray, seeds: np.ndarray | None = None,
               both: bool = False, levels: int | None = None) -> tuple[np.ndarray, np.ndarray] | None:
        """LK tracks of the reference corners into ``frame`` seeded by ``H`` (or at ``seeds`` (M, 2), input pixels
        of every corner, where finite; ``both``: from each, keeping per corner the track with the smaller
        forward-backward error) over ``levels`` pyramid levels (default ``lk_levels``): (reference corner index,
        input pixels)."""
        rf = ref.frame
        if len(ref.corners) == 0 or rf.gray is None or frame.gray is None or rf.gray.shape != frame.gray.shape:
            return None
        s = frame.scale
        p0 = ((ref.corners + 0.5) * s - 0.5).astype(np.float32)
        from_H = cv2.perspectiveTransform(ref.corners[None], H)[0]
        starts = [from_H] if seeds is None else [np.where(np.isfinite(seeds), seeds, from_H)]
        if both and seeds is not None:
            starts.append(from_H)
        best = None
        for start in starts:
            lk = self._lk(rf.gray, frame, p0, ((start + 0.5) * s - 0.5).astype(np.float32),
                          self.config.lk_levels if levels is None else levels)
            if lk is None:
                continue
            if best is None:
                best = lk
            else:  # per corner, the track whose forward-backward error is smaller
                take = lk[0] & (~best[0] | (lk[2] < best[2]))
                best = (best[0] | lk[0], np.where(take[:, None], lk[1], best[1]), np.where(take, lk[2], best[2]))
        if best is None:
            return None
        idx = np.nonzero(best[0])[0]
        return idx, (best[1][idx].astype(np.float64) + 0.5) / s - 0.5

    def _lk_criteria(self) -> tuple[int, int, float]:
        cfg = self.config
        return (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.lk_iterations, cfg.lk_epsilon_px)

    def _lk(self, ref_gray: np.ndarray, frame: _Frame, p0: np.ndarray, p1: np.ndarray, levels: int):
        """Pyramidal LK (``levels`` levels above the image) of the reference corners ``p0`` (M, 2) from the
        starts ``p1``, processing pixels, with the forward-backward check: (valid (M,), tracked pixels (M, 2),
        forward-backward error (M,)) or None."""
        cfg = self.config
        win = (cfg.lk_window_px, cfg.lk_window_px)
        crit = self._lk_criteria()
        p1, st, _ = cv2.calcOpticalFlowPyrLK(ref_gray, frame.gray, p0, p1.copy(), winSize=win, maxLevel=levels,
                                             criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        if p1 is None:
            return None
        ok = (st.ravel() == 1) & _on_static_structure(frame, p1)
        fb = self._backward_errors(ref_gray, frame, p0, p1, ok, levels)
        ok &= fb < cfg.lk_fb_max_px
        return ok, p1, fb

    def _backward_errors(self, ref_gray: np.ndarray, frame: _Frame, p0: np.ndarray, p1: np.ndarray,
                         check: np.ndarray, levels: int) -> np.ndarray:
        """(M,) forward-backward errors (processing pixels) of the tracks ``p0`` -> ``p1`` (M, 2) from
        ``ref_gray`` into ``frame``: LK from each ``p1`` back into ``ref_gray``, started at ``p0``, for the tracks
        ``check`` (M,) only; infinite for the others and where the backward track is lost. LK tracks each point
        on its own, so leaving out tracks that already failed changes none of the others."""
        cfg = self.config
        fb = np.full(len(p0), np.inf)
        idx = np.nonzero(check)[0]
        if len(idx):
            pb, st_b, _ = cv2.calcOpticalFlowPyrLK(frame.gray, ref_gray, p1[idx], p0[idx].copy(),
                                                   winSize=(cfg.lk_window_px, cfg.lk_window_px), maxLevel=levels,
                                                   criteria=self._lk_criteria(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
            fb[idx] = np.where(st_b.ravel() == 1, np.linalg.norm(pb - p0[idx], axis=1), np.inf)
        return fb

    def _match(self, desc_ref: np.ndarray, desc_cur: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if desc_ref is None or desc_cur is None or len(desc_ref) < 2 or len(desc_cur) < 2:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        knn = self._matcher.knnMatch(desc_ref, desc_cur, k=2)
        ratio = self.config.ratio_test
        pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
        if not pairs:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        pairs_arr = np.array(pairs, np.int64)
        # One reference feature per current feature (keep the first, i.e. the lowest reference index).
        _, first = np.unique(pairs_arr[:, 1], return_index=True)
        pairs_arr = pairs_arr[np.sort(first)]
        return pairs_arr[:, 0], pairs_arr[:, 1]

    # ------------------------------------------------------------------ geometry

    def ground_rays(self, points: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit ego rays of pixels under the reference pose, and the inverse depth of their ground intersection."""
        homog = np.column_stack([points, np.ones(len(points))])
        rays = homog @ np.linalg.inv(K).T @ T[:3, :3]  # R^T applied to row vectors: camera -> ego
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        center = -T[:3, :3].T @ T[:3, 3]
        dz = rays[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(dz < -1e-9, -center[2] / dz, np.inf)
        inv_depth = np.where((depth > 0) & (depth < self.config.far_range_m), 1.0 / depth, 0.0)
        return rays, inv_depth

    @staticmethod
    def predict_pixels(d: np.ndarray, rays: np.ndarray, inv_depth: np.ndarray, K: np.ndarray, T_ref: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) in the current image of reference features under the offset ``d`` (rad, m) from ``T_ref``.

        A feature is ``X = c + ray / w`` (``w`` its inverse depth, 0 at infinity); the moved camera sees
        ``C'_R^T (X - c - t) = C'_R^T (ray - w t) / w``, whose projection does not depend on the scale ``1 / w``.
        """
        d = np.asarray(d, np.float64)[None, :]
        return _project(_camera_rotations(d, T_ref), d[:, 3:], rays, inv_depth, K)[0]

    @staticmethod
    def predict_pixels_with_jacobian(d: np.ndarray, rays: np.ndarray, inv_depth: np.ndarray, K: np.ndarray,
                                     T_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict_pixels` (N, 2) and its Jacobian (N, 2, 6) by the offset ``d`` (per radian, per metre)."""
        pix, jac = _project_with_jacobian(np.asarray(d, np.float64)[None, :], rays, inv_depth, K, T_ref)
        return pix[0], jac[0]

    def _free_depth(self, d: np.ndarray, rays: np.ndarray, ground_inv_depth: np.ndarray, p_cur: np.ndarray,
                    K: np.ndarray, T_ref: np.ndarray, gain: float) -> np.ndarray:
        """Per-feature inverse depth: the ground's, unless a nearer point on the ray (above the ground) fits better.

        A static feature lies on its reference ray no farther than the ground (``w >= w_ground``; above the
        horizon ``w >= 0``). Under the current offset the best ``w`` is one Gauss-Newton step along the epipolar
        direction; it is taken only where it lowers the residual by ``gain`` pixels (off-ground structure),
        so ground features keep the ground depth and carry the translation.
        """
        return self._free_depths(np.asarray(d, np.float64)[None, :], rays, ground_inv_depth, p_cur, K, T_ref, gain)[0]

    def _free_depths(self, d: np.ndarray, rays: np.ndarray, ground_inv_depth: np.ndarray, p_cur: np.ndarray,
                     K: np.ndarray, T_ref: np.ndarray, gain: float, terms=None) -> np.ndarray:
        """(M, N) :meth:`_free_depth` under each offset of ``d`` (M, 6), evaluated together (``terms``: their
        :func:`_ray_terms` when the caller has them)."""
        if terms is None:
            terms = _ray_terms(_camera_rotations(d, T_ref), d[:, 3:], rays, K)

        def residual(w):
            return _pixels_from_terms(terms, w) - p_cur[None]

        w0 = ground_inv_depth
        r0 = residual(w0)
        step = 1e-4
        g = (residual(w0 + step) - r0) / step
        gg = (g * g).sum(axis=-1)
        w_max = 1.0 / self.config.min_depth_m
        with np.errstate(divide="ignore", invalid="ignore"):
            w = w0 - (g * r0).sum(axis=-1) / gg
        w = np.where(np.isfinite(w) & (gg > 1e-6), w, w0)
        for _ in range(2):  # the projection is not linear in w: two more steps from the first guess
            wc = np.clip(w, w0, w_max)
            r = residual(wc)
            gw = (residual(wc + step) - r) / step
            ggw = (gw * gw).sum(axis=-1)
            with np.errstate(divide="ignore", invalid="ignore"):
                w_next = wc - (gw * r).sum(axis=-1) / ggw
            w = np.where(np.isfinite(w_next) & (ggw > 1e-6), w_next, w)
        w = np.clip(w, w0, w_max)
        e0 = np.linalg.norm(r0, axis=-1)
        e1 = np.linalg.norm(residual(w), axis=-1)
        better = np.isfinite(e1) & np.isfinite(e0) & (e1 < e0 - gain)
        return np.where(better, w, w0)

    @staticmethod
    def _rotation_seed(H: np.ndarray, K_ref: np.ndarray, K_cur: np.ndarray, T_ref: np.ndarray) -> np.ndarray | None:
        """[roll, pitch, yaw] (rad) of the rotation nearest to the homography ``H`` (reference -> current pixels).

        A rotation ``R_d`` about the centre maps pixels by ``K C_R^T R_d^T C_R K^-1``; so ``R_d = C_R M^T C_R^T``
        with ``M`` the rotation nearest to ``K_cur^-1 H K_ref`` (scale and sign removed).
        """
        m = np.linalg.inv(K_cur) @ H @ K_ref
        if not np.all(np.isfinite(m)):
            return None
        u, s, vt = np.linalg.svd(m)
        if s[0] <= 0:
            return None
        r = u @ vt
        if np.linalg.det(r) < 0:
            return None
        c_r = T_ref[:3, :3].T
        r_d = c_r @ r.T @ c_r.T
        angles = _euler(r_d)
        return angles if np.all(np.isfinite(angles)) else None

    def _eliminate_far_depths(self, d, far, a, z, pred, jac, residual, inv_depth, w, s2, info, grad, floor,
                              whitening=None):
        """One Gauss-Newton step's normal equations with the inverse depths ``inv_depth[far]`` (1/m, >= 0) of
        the features ``far`` (indices) eliminated (Schur complement), under a prior about ``floor`` (F,) (the
        least inverse depth each may take: 0 for a feature at infinity, the ground's for one that may stand on
        it) of 1-sigma ``1 / far_depth_prior_m`` at infinity and ``1 / far_ground_prior_m`` on the
        ground: a feature at unknown distance then
        constrains the offset only across the direction its depth moves it (its epipolar line). A feature held
        at its floor whose best depth under the current offset is beyond it stays there and keeps its full
        constraint (it cannot be beyond).

        ``a`` (3, 3), ``z`` (N,), ``pred`` (N, 2): the current projection (:func:`_project_one_with_jacobian`) of
        the features at ``inv_depth`` (N,); ``jac`` (N, 2, 6) and ``residual`` (N, 2) its Jacobian and residual as
        the fit weighs them (whitened by ``whitening`` (N, 2, 2), which turns the depth's derivative alike, or
        None); ``w`` (N,) the robust weights; ``s2`` the residual scale; ``info`` (6, 6), ``grad`` (6,) the full
        normal equations. Returns the reduced ``(info, grad)`` and the terms :meth:`_far_depth_step` turns an
        offset step into depth steps."""
        d_uvw = -(d[3:] @ a)  # d uvw / d inverse depth: the same for every feature (uvw = (ray - w t) a)
        g = (d_uvw[None, :2] - pred[far] * d_uvw[2]) / z[far, None]  # (F, 2) d pixel / d inverse depth
        if whitening is not None:
            g = np.matmul(whitening[far], g[:, :, None])[:, :, 0]
        wf = w[far]
        r = residual[far]
        jac_far = jac[far]
        lam = np.where(floor > 0, self.config.far_ground_prior_m, self.config.far_depth_prior_m) ** 2
        gg = wf * (g * g).sum(axis=1) / s2 + lam
        jg = (g[:, None, :] @ jac_far)[:, 0, :] * (wf / s2)[:, None]  # (F, 6)
        gr = wf * (g * r).sum(axis=1) / s2 + lam * (inv_depth[far] - floor)
        best = inv_depth[far] - gr / gg
        free = np.isfinite(best) & np.isfinite(gg) & ((best > floor) | (inv_depth[far] > floor))
        jg_f, gg_f, gr_f = jg[free], gg[free], gr[free]
        info = info - (jg_f.T / gg_f) @ jg_f
        grad = grad - jg_f.T @ (gr_f / gg_f)
        return info, grad, (jg, gr, gg, free)

    @staticmethod
    def _far_depth_step(terms, delta: np.ndarray) -> np.ndarray:
        """The eliminated inverse depths' step (F,) for the offset's step ``delta`` (6,) (back-substitution;
        ``terms`` from :meth:`_eliminate_far_depths`); 0 for the features kept at infinity."""
        jg, gr, gg, free = terms
        return np.where(free, -(gr + jg @ delta) / gg, 0.0)

    def _gauss_newton(self, d0: np.ndarray, rays: np.ndarray, inv_depth: np.ndarray, p_cur: np.ndarray,
                      K: np.ndarray, T_ref: np.ndarray, huber: float, hold_rotation: bool = False,
                      hold: tuple[np.ndarray, np.ndarray] | None = None, weights: np.ndarray | None = None,
                      whitening: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
        """Robust Gauss-Newton over the 6 offsets (IRLS, Huber); returns the offset, its covariance and success.
        ``hold_rotation``: the rotation stays at ``d0``'s (only the translation is fitted). ``hold``: (offset (6,),
        1-sigma (6,), rad and m) a prior towards the held explanation; the covariance returned leaves it out (it
        is what the images say, not what the prior adds). ``weights`` (N,): each feature's weight beside
        Huber's (:meth:`_depth_weights`). ``whitening`` (N, 2, 2): each feature's residual and Jacobian are
        multiplied by it before Huber's weight is taken (:meth:`_aperture_whitening`). With ``far_depth_joint``
        the features given at infinity (inverse depth 0), and those given a ground depth beyond
        ``far_ground_joint_m``, have their inverse depth solved with the offset (:meth:`_eliminate_far_depths`),
        at least the one given."""
        n = len(rays)
        if n < 6:
            return d0, np.full((6, 6), np.inf), False
        prior_info = np.zeros((6, 6))
        prior_info[3:, 3:] = np.diag(1.0 / np.square(np.asarray(self.config.translation_prior_m, np.float64)))
        prior_mean = np.zeros(6)
        if hold_rotation:
            prior_info[:3, :3] = np.eye(3) * 1e12
            prior_mean[:3] = d0[:3]
        hold_info = np.zeros((6, 6))
        if hold is not None:
            hold_info = np.diag(1.0 / np.square(np.asarray(hold[1], np.float64)))
            prior_mean_hold = np.asarray(hold[0], np.float64)
        d = d0.astype(np.float64).copy()
        cfg = self.config
        joint = inv_depth == 0
        if cfg.far_ground_joint_m > 0:
            joint = joint | (inv_depth < 1.0 / cfg.far_ground_joint_m)
        far = np.nonzero(joint)[0] if cfg.far_depth_joint else np.zeros(0, np.int64)
        floor = np.asarray(inv_depth, np.float64)[far].copy()
        # the far features' entries are solved below, in a copy; without them the caller's array is only read
        inv_depth = inv_depth.astype(np.float64) if len(far) else np.asarray(inv_depth, np.float64)
        info = None
        for _ in range(self.config.gn_iterations):
            pred, jac, a, z = _project_one_with_jacobian(d, rays, inv_depth, K, T_ref)
            r2 = pred - p_cur
            jac_fit = jac
            if whitening is not None:
                r2 = np.matmul(whitening, r2[:, :, None])[:, :, 0]
                jac_fit = np.matmul(whitening, jac)
            r = r2.ravel()
            if not np.all(np.isfinite(r)):
                return d, np.full((6, 6), np.inf), False
            J = jac_fit.reshape(2 * n, 6)  # rows u0, v0, u1, ... as r
            e = np.hypot(r[0::2], r[1::2])
            w = np.where(e <= huber, 1.0, huber / np.maximum(e, 1e-12))
            if weights is not None:
                w = w * weights
            w2 = np.repeat(w, 2)
            jtw = J.T * w2
            # Noise scale from the robust residuals; the prior is in the same (pixel^2) units through s2.
            dof = max(2 * n - 6, 1)
            s2 = max(float((w2 * r * r).sum()) / dof, 1e-8)
            info = jtw @ J / s2 + prior_info
            grad = jtw @ r / s2 + prior_info @ (d - prior_mean)
            if hold is not None:
                grad = grad + hold_info @ (d - prior_mean_hold)
            far_terms = None
            if len(far):
                info, grad, far_terms = self._eliminate_far_depths(d, far, a, z, pred, jac_fit, r2, inv_depth, w,
                                                                   s2, info, grad, floor, whitening)
            try:
                delta = -np.linalg.solve(info + hold_info, grad)
            except np.linalg.LinAlgError:
                return d, np.full((6, 6), np.inf), False
            if not np.all(np.isfinite(delta)):
                return d, np.full((6, 6), np.inf), False
            d = d + delta
            if far_terms is not None:
                inv_depth[far] = np.clip(inv_depth[far] + self._far_depth_step(far_terms, delta), floor,
                                         1.0 / self.config.min_depth_m)
            if np.abs(delta[:3]).max() < self.config.gn_step_rad and np.abs(delta[3:]).max() < self.config.gn_step_m:
                break
        # Covariance at the solution (residual-scaled; with the far features' depths eliminated).
        pred = self.predict_pixels(d, rays, inv_depth, K, T_ref)
        r = (pred - p_cur).ravel()
        if not np.all(np.isfinite(r)) or info is None:
            return d, np.full((6, 6), np.inf), False
        try:
            cov = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            return d, np.full((6, 6), np.inf), False
        return d, cov, bool(np.all(np.isfinite(cov)))
