"""Procedural first-person road scenes and the steering a pure-pursuit driver needs for them.

Each silo's home is one vehicle with a `VehicleProfile`: the region it drives in (road
surface, roadside, skyline, roadside objects), its camera intrinsics (height, pitch, field
of view, roll/pitch jitter, blur, sensor noise) and its driving style (lookahead,
wheelbase, lane keeping), plus the fleet shifts real vehicles have, one axis each
(`AXES`), at their strongest here; synth.py's heterogeneity dial H decides how much of a
silo's data comes from its own vehicle and how much from the whole fleet:

- calibration: the vehicle's steering sensor reads gain * true + offset (labels only);
- mount: the camera sits `camera_x_m` to the right of the vehicle's axis and is yawed
  `camera_yaw_rad` to the right (images only: the label is the vehicle's steering);
- traffic: left-hand-traffic vehicles live in a mirrored world (the image flipped left to
  right and the true steering negated: the two stay consistent);
- conditions: every vehicle drives one condition only (clear day, night, rain or fog);
- label skew: every vehicle drives one road class (highway: straights and gentle arcs;
  mountain: tight arcs and S-bends);
- quantity: the vehicle's share of the fleet's frames (a Zipf law over the fleet, drawn
  in synth.py from `frame_share`).

Geometry (vehicle frame, metres; x to the right, z ahead, camera at height h):
the road centreline is the cubic x_c(z) = x0 + psi z + k0 z^2 / 2 + k1 z^3 / 6 (lateral
offset x0, relative heading psi, curvature k0 changing at rate k1: k1 = 0 is an arc or a
straight, k1 of the opposite sign to k0 an S-bend). A ground pixel at row offset v' below
the horizon and column offset u' (after camera roll) sees z = h f / v', x = u' z / f. A
camera mounted dx to the right and yawed by a sees, to first order, x0 - dx and psi - a.

Label (pure pursuit, Coulter 1992): the driver aims at the centre of its lane at the
lookahead distance L, lateral offset y_t; the arc through it has curvature
kappa = 2 y_t / L^2 and the Ackermann front-wheel angle is delta = atan(wheelbase kappa).
The true steering is delta / MAX_STEERING_RAD clipped to [-1, 1]; positive steers right.
The recorded label is the calibrated one, clip(gain * true + offset, -1, 1).

Speed: frames are rendered in batches, vectorised over the batch at half resolution, then
upscaled with OpenCV; textures, skylines and noise are precomputed once per profile.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

MAX_STEERING_RAD = 0.35
"""Front-wheel angle that maps to label 1.0 (about 20 degrees)."""

FAR_Z_M = 400.0
TEXTURE_SIZE = 128  # power of two: texture lookups wrap with a bit mask
SKYLINE_SIZE = 512
NOISE_BANK = 16
MAX_OBJECTS = 6

REGIONS: dict[str, dict] = {
    # road/side brightness in [0, 1], texture contrasts, skyline height (fraction of the
    # render height), object kinds and how many per frame, marking styles and their odds
    "temperate": dict(road=0.34, road_tex=0.18, side=0.42, side_tex=0.45, side_stripes=0.0,
                      band=0.05, band_int=0.30, objects=("tree", "pole"), n_objects=3.0,
                      markings=(0.7, 0.3, 0.0), road_width=7.0),
    "desert": dict(road=0.42, road_tex=0.12, side=0.72, side_tex=0.20, side_stripes=0.0,
                   band=0.09, band_int=0.55, objects=("pole",), n_objects=1.0,
                   markings=(0.3, 0.5, 0.2), road_width=7.5),
    "alpine": dict(road=0.30, road_tex=0.20, side=0.86, side_tex=0.10, side_stripes=0.0,
                   band=0.22, band_int=0.62, objects=("tree", "pole"), n_objects=2.0,
                   markings=(0.4, 0.6, 0.0), road_width=6.0),
    "urban": dict(road=0.38, road_tex=0.10, side=0.55, side_tex=0.30, side_stripes=1.0,
                  band=0.30, band_int=0.35, objects=("building", "pole", "car"), n_objects=4.0,
                  markings=(0.8, 0.2, 0.0), road_width=8.0),
    "forest": dict(road=0.28, road_tex=0.25, side=0.26, side_tex=0.55, side_stripes=0.0,
                   band=0.35, band_int=0.16, objects=("tree",), n_objects=5.0,
                   markings=(0.3, 0.2, 0.5), road_width=5.5),
    "coastal": dict(road=0.45, road_tex=0.15, side=0.60, side_tex=0.25, side_stripes=0.0,
                    band=0.02, band_int=0.50, objects=("pole", "car"), n_objects=2.0,
                    markings=(0.5, 0.5, 0.0), road_width=7.0),
}
MARKING_STYLES = ("dashed", "solid", "none")
WEATHERS = ("clear", "rain", "fog")
LIGHTS = ("day", "dusk", "night", "glare")
CONDITIONS = ("day", "night", "rain", "fog")
ROAD_CLASSES = ("highway", "mountain")

AXES = ("calibration", "mount", "traffic", "conditions", "label_skew", "quantity")
"""The fleet shifts, each its own axis, scored one by one by `fedcdl data inspect`."""

# The axes at their strongest (H = 1); the fleet's vehicles are spread evenly over these ranges.
CALIBRATION_OFFSET_MAX = 0.05
"""Largest steering-sensor offset, label units (0.05 of MAX_STEERING_RAD is 1 degree of wheel angle).
Kept small on purpose: a vehicle is recognisable from its pictures, so a model learns its bias
however the frames are dealt (measured: at 0.15 the IID deal's error was mostly these biases)."""
CALIBRATION_GAIN_MAX = 1.1
"""Steering-sensor gains span [1 / CALIBRATION_GAIN_MAX, CALIBRATION_GAIN_MAX] (log-evenly)."""
MOUNT_OFFSET_MAX_M = 0.4
"""Largest lateral offset of the camera from the vehicle's axis [m]."""
MOUNT_YAW_MAX_RAD = 0.05
"""Largest camera yaw [rad] (2.9 degrees)."""
QUANTITY_ZIPF_EXPONENT = 1.0
"""Frame shares follow rank ** -exponent over the fleet (the largest logger has rank 1)."""

_ROAD_CLASS_MIX = {  # shares of straight, arc, S-bend; largest curvature [1/m] (low, high)
    "highway": ((0.55, 0.45, 0.0), (0.010, 0.016)),
    "mountain": ((0.05, 0.35, 0.60), (0.050, 0.062)),
}


@dataclass(frozen=True)
class VehicleProfile:
    """One vehicle: where it drives, in what conditions, with what camera and sensor, how."""

    silo: int  # the silo this vehicle is the home of
    region: str
    # roads: probabilities of straight, arc, S-bend; largest curvature [1/m]; right-turn odds
    road_mix: tuple[float, float, float]
    curvature_max_per_m: float
    right_turn_prob: float
    road_width_m: float
    # conditions
    weather_mix: tuple[float, float, float]
    light_mix: tuple[float, float, float, float]
    # camera
    camera_height_m: float
    camera_pitch_rad: float
    focal_fraction: float  # focal length / image width
    roll_jitter_rad: float
    pitch_jitter_rad: float
    blur_prob: float
    noise_sigma: float
    exposure_gain: float
    # driving style
    lookahead_m: float
    wheelbase_m: float
    lane_position: float  # target lateral position as a fraction of road width (0.25 = right lane)
    lateral_error_m: float
    heading_error_rad: float
    steering_noise: float
    # fleet axes (AXES)
    calibration_offset: float = 0.0
    calibration_gain: float = 1.0
    camera_x_m: float = 0.0  # camera to the right of the vehicle's axis
    camera_yaw_rad: float = 0.0  # camera turned to the right
    left_hand_traffic: bool = False
    condition: str = "day"
    road_class: str = "highway"
    frame_share: float = 0.0  # this vehicle's share of the fleet's train frames

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _evenly(rng: np.random.Generator, n: int, low: float, high: float) -> np.ndarray:
    """n values evenly spaced over [low, high], in a seeded random order over the vehicles."""
    values = np.linspace(low, high, n) if n > 1 else np.full(1, (low + high) / 2)
    return values[rng.permutation(n)]


def make_profiles(num_silos: int, seed: int, axes: tuple[str, ...] | list[str] = AXES) -> list[VehicleProfile]:
    """The fleet: one vehicle per silo, the named axes at their strongest; deterministic in
    (num_silos, seed). An axis left out of `axes` is neutral for every vehicle (no
    calibration error, centred camera, right-hand traffic, the fleet's average condition and
    road mixes, equal frame shares) and changes nothing else: the other draws stay the same.

    Regions cycle; camera intrinsics and driving style are drawn per vehicle. The axes are
    spread evenly over the fleet, each in its own seeded order (so they are not confounded):
    calibration offsets over [-CALIBRATION_OFFSET_MAX, +max] and gains log-evenly over
    [1/CALIBRATION_GAIN_MAX, max], both re-centred so that the frame-weighted fleet has
    mean offset 0 and mean gain 1 (no fleet-wide bias, only per-vehicle ones); camera
    offsets over [-MOUNT_OFFSET_MAX_M, +max] and yaws over [-MOUNT_YAW_MAX_RAD, +max];
    floor(n/2) vehicles in left-hand traffic; conditions cycle day, night, rain, fog;
    road classes alternate highway, mountain; frame shares are Zipf over a random ranking.
    """
    unknown = set(axes) - set(AXES)
    if unknown:
        raise ValueError(f"unknown heterogeneity axes {sorted(unknown)}; known: {', '.join(AXES)}")
    region_names = list(REGIONS)
    offset = int(np.random.default_rng([seed, 1]).integers(len(region_names)))
    n = num_silos
    fleet = np.random.default_rng([seed, 4])
    ranks = fleet.permutation(n) + 1
    share = ranks.astype(np.float64) ** -QUANTITY_ZIPF_EXPONENT if "quantity" in axes else np.ones(n)
    share /= share.sum()
    offsets = _evenly(fleet, n, -CALIBRATION_OFFSET_MAX, CALIBRATION_OFFSET_MAX)
    offsets -= float(share @ offsets)
    gains = np.exp(_evenly(fleet, n, -np.log(CALIBRATION_GAIN_MAX), np.log(CALIBRATION_GAIN_MAX)))
    gains /= float(share @ gains)
    camera_x = _evenly(fleet, n, -MOUNT_OFFSET_MAX_M, MOUNT_OFFSET_MAX_M)
    camera_yaw = _evenly(fleet, n, -MOUNT_YAW_MAX_RAD, MOUNT_YAW_MAX_RAD)
    left_hand = np.zeros(n, bool)
    left_hand[fleet.permutation(n)[: n // 2]] = True
    condition = [CONDITIONS[i % len(CONDITIONS)] for i in fleet.permutation(n)]
    road_class = [ROAD_CLASSES[i % len(ROAD_CLASSES)] for i in fleet.permutation(n)]
    profiles = []
    for silo in range(n):
        rng = np.random.default_rng([seed, 2, silo])
        region = region_names[(silo + offset) % len(region_names)]
        spec = REGIONS[region]
        if "label_skew" in axes:
            road_mix, (curvature_low, curvature_high) = _ROAD_CLASS_MIX[road_class[silo]]
        else:  # the fleet's average road mix, every curvature
            road_mix = tuple(np.mean([mix for mix, _ in _ROAD_CLASS_MIX.values()], axis=0))
            curvature_low = min(low for _, (low, _high) in _ROAD_CLASS_MIX.values())
            curvature_high = max(high for _, (_low, high) in _ROAD_CLASS_MIX.values())
        curvature_max = rng.uniform(curvature_low, curvature_high)
        right_turn_prob = float(np.clip(rng.beta(2.0, 2.0), 0.15, 0.85))
        # one condition per vehicle: disjoint cells of the light x weather grid
        day, dusk, glare = rng.dirichlet([5.0, 1.5, 1.0 + (region == "desert")])
        if condition[silo] == "day":  # clear weather, day / dusk / low sun
            weather, light = (1.0, 0.0, 0.0), (day, dusk, 0.0, glare)
        elif condition[silo] == "night":  # clear nights, headlights only
            weather, light = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0)
        else:  # rain-only or fog-only, by day or dusk
            weather = (0.0, 1.0, 0.0) if condition[silo] == "rain" else (0.0, 0.0, 1.0)
            light = (day / (day + dusk), dusk / (day + dusk), 0.0, 0.0)
        truck = rng.uniform() < 0.3
        profiles.append(VehicleProfile(
            silo=silo, region=region,
            road_mix=tuple(float(p) for p in road_mix),
            curvature_max_per_m=float(curvature_max),
            right_turn_prob=right_turn_prob,
            road_width_m=float(spec["road_width"] * rng.uniform(0.9, 1.1)),
            weather_mix=tuple(float(p) for p in weather),
            light_mix=tuple(float(p) for p in light),
            camera_height_m=float(rng.uniform(2.0, 2.6) if truck else rng.uniform(1.15, 1.6)),
            camera_pitch_rad=float(rng.uniform(-0.02, 0.08)),
            focal_fraction=float(rng.uniform(0.75, 1.05)),
            roll_jitter_rad=float(rng.uniform(0.0, 0.035)),
            pitch_jitter_rad=float(rng.uniform(0.0, 0.02)),
            blur_prob=float(rng.uniform(0.0, 0.5)),
            noise_sigma=float(rng.uniform(0.005, 0.04)),
            exposure_gain=float(rng.uniform(0.85, 1.2)),
            lookahead_m=float(rng.uniform(7.0, 14.0)),
            wheelbase_m=float(rng.uniform(3.8, 4.6) if truck else rng.uniform(2.5, 3.0)),
            lane_position=float(0.25 if spec["markings"][2] < 0.4 else rng.choice([0.0, 0.25])),
            lateral_error_m=float(rng.uniform(0.1, 0.5)),
            heading_error_rad=float(rng.uniform(0.005, 0.03)),
            steering_noise=float(rng.uniform(0.0, 0.03)),
            calibration_offset=float(offsets[silo]),
            calibration_gain=float(gains[silo]),
            camera_x_m=float(camera_x[silo]),
            camera_yaw_rad=float(camera_yaw[silo]),
            left_hand_traffic=bool(left_hand[silo]),
            condition=condition[silo],
            road_class=road_class[silo],
            frame_share=float(share[silo]),
        ))
    neutral: dict = {}
    if "calibration" not in axes:
        neutral.update(calibration_offset=0.0, calibration_gain=1.0)
    if "mount" not in axes:
        neutral.update(camera_x_m=0.0, camera_yaw_rad=0.0)
    if "traffic" not in axes:
        neutral.update(left_hand_traffic=False)
    if "conditions" not in axes:
        neutral.update(condition="mixed",
                       weather_mix=tuple(float(v) for v in np.mean([q.weather_mix for q in profiles], axis=0)),
                       light_mix=tuple(float(v) for v in np.mean([q.light_mix for q in profiles], axis=0)))
    if "label_skew" not in axes:
        neutral.update(road_class="mixed")
    return [dataclasses.replace(profile, **neutral) for profile in profiles]


def _fractal_noise(rng: np.random.Generator, size: int, octaves: int = 4, stripes: float = 0.0) -> np.ndarray:
    """Tileable-enough zero-mean noise in about [-1, 1] (sum of upsampled random grids)."""
    out = np.zeros((size, size), np.float32)
    amplitude = 1.0
    for octave in range(octaves):
        cells = 4 * 2 ** octave
        grid = rng.standard_normal((cells, cells)).astype(np.float32)
        grid = np.concatenate([grid, grid[:1]], axis=0)
        grid = np.concatenate([grid, grid[:, :1]], axis=1)
        up = cv2.resize(grid, (size + size // cells, size + size // cells), interpolation=cv2.INTER_CUBIC)
        out += amplitude * up[:size, :size]
        amplitude *= 0.55
    if stripes:
        # field rows / kerbs / facades: stripes along z (axis 0)
        out += stripes * np.sign(np.sin(np.arange(size, dtype=np.float32) * (2 * np.pi / 16)))[:, None]
    out -= out.mean()
    out /= max(float(np.abs(out).max()), 1e-6)
    return out


@dataclass
class _ProfileAssets:
    """Per-profile precomputed arrays (textures, skyline, noise, rain streaks)."""

    road_texture: np.ndarray  # flat (T*T,) float32
    side_texture: np.ndarray
    skyline_down: np.ndarray  # (SKYLINE_SIZE,) float32, minus the skyline height in render pixels
    skyline_texture: np.ndarray  # (SKYLINE_SIZE,) intensity offsets
    noise: np.ndarray  # (NOISE_BANK, r, r) float32 sensor noise, already scaled by noise_sigma
    rain: np.ndarray  # (r2, r2) float32 streak layer, r2 = 2 r (read flat with np.take)


def _make_assets(profile: VehicleProfile, seed: int, render_size: int) -> _ProfileAssets:
    rng = np.random.default_rng([seed, 3, profile.silo])
    spec = REGIONS[profile.region]
    size = TEXTURE_SIZE
    road = _fractal_noise(rng, size, octaves=4)
    # cracks / patches: a few darker blobs
    side = _fractal_noise(rng, size, octaves=4, stripes=spec["side_stripes"] * 0.6)
    x = np.arange(SKYLINE_SIZE, dtype=np.float32)
    skyline = np.zeros(SKYLINE_SIZE, np.float32)
    for harmonic in range(1, 7):
        skyline += rng.uniform(0.2, 1.0) / harmonic * np.sin(2 * np.pi * harmonic * x / SKYLINE_SIZE
                                                            + rng.uniform(0, 2 * np.pi))
    if profile.region in ("forest", "temperate"):
        skyline += 0.35 * rng.standard_normal(SKYLINE_SIZE).astype(np.float32)  # tree tops
    if profile.region == "urban":
        blocks = np.repeat(rng.uniform(0.2, 1.6, SKYLINE_SIZE // 16), 16).astype(np.float32)
        skyline = 0.3 * skyline + blocks
    skyline = skyline - skyline.min()
    skyline = skyline / max(float(skyline.max()), 1e-6)
    skyline = (0.25 + 0.75 * skyline) * spec["band"] * render_size
    skyline_texture = 0.08 * rng.standard_normal(SKYLINE_SIZE).astype(np.float32)
    noise = rng.standard_normal((NOISE_BANK, render_size, render_size)).astype(np.float32)
    noise *= np.float32(profile.noise_sigma)
    rain_size = 2 * render_size
    rain = np.zeros((rain_size, rain_size), np.float32)
    slant = rng.uniform(-0.3, 0.3)
    for _ in range(rain_size * 2):
        x0, y0 = rng.uniform(0, rain_size, 2)
        length = rng.uniform(0.03, 0.09) * rain_size
        cv2.line(rain, (int(x0), int(y0)), (int(x0 + slant * length), int(y0 + length)),
                 float(rng.uniform(0.3, 1.0)), 1, cv2.LINE_AA)
    return _ProfileAssets(road.ravel(), side.ravel(), -skyline, skyline_texture, noise, rain)


def sample_frame_parameters(profile: VehicleProfile, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    """Draw the per-frame scene, condition and camera parameters for n frames of one profile.

    x0 and heading are the road as the camera sees it (its mount applied); the labels come
    from the vehicle's frame: steering_true (mirrored for left-hand traffic), steering (the
    calibrated sensor's reading, the training label), mount_steering (how much steering the
    mount fakes to a driver that trusted the camera), mirrored (flip the image left to right).
    """
    p = profile
    spec = REGIONS[p.region]
    road_type = rng.choice(3, size=n, p=np.asarray(p.road_mix))
    sign = np.where(rng.uniform(size=n) < p.right_turn_prob, 1.0, -1.0)
    magnitude = p.curvature_max_per_m * rng.uniform(0.15, 1.0, n) ** 1.5
    k0 = np.where(road_type == 0, rng.normal(0.0, 0.0015, n), sign * magnitude)
    flip_at_m = rng.uniform(12.0, 40.0, n)
    k1 = np.where(road_type == 2, -2.0 * k0 / flip_at_m, 0.0)
    width = p.road_width_m * rng.uniform(0.9, 1.1, n)
    lateral_error = rng.normal(0.0, p.lateral_error_m, n)
    x0 = -p.lane_position * width + lateral_error
    heading = rng.normal(0.0, p.heading_error_rad, n) + 0.3 * k0 * p.lookahead_m  # drivers cut into turns
    lookahead = p.lookahead_m * rng.uniform(0.85, 1.15, n)
    weather = rng.choice(3, size=n, p=np.asarray(p.weather_mix))
    light = rng.choice(4, size=n, p=np.asarray(p.light_mix))
    marking = rng.choice(3, size=n, p=np.asarray(spec["markings"]))
    params = dict(
        road_type=road_type, k0=k0, k1=k1, width=width, x0=x0, heading=heading,
        lookahead=lookahead, weather=weather, light=light, marking=marking,
        height=p.camera_height_m * rng.uniform(0.95, 1.05, n),
        pitch=p.camera_pitch_rad + rng.normal(0.0, p.pitch_jitter_rad, n),
        roll=rng.normal(0.0, p.roll_jitter_rad, n),
        tex_phase=rng.uniform(0.0, 1000.0, n),
        fog_m=np.where(weather == 2, rng.uniform(25.0, 90.0, n), 1e9),
        rain=np.where(weather == 1, rng.uniform(0.25, 0.7, n), 0.0),
        sun_u=rng.uniform(0.1, 0.9, n),
        glare=np.where(light == 3, rng.uniform(0.5, 1.0, n), 0.0),
        blur=np.where(rng.uniform(size=n) < p.blur_prob, rng.uniform(0.5, 1.5, n), 0.0),
        noise_index=rng.integers(0, NOISE_BANK, n),
        rain_offset=rng.integers(0, 1 << 20, (n, 2)),
        skyline_offset=rng.integers(0, SKYLINE_SIZE, n),
        n_objects=np.minimum(rng.poisson(spec["n_objects"], n), MAX_OBJECTS),
        object_z=rng.uniform(6.0, 80.0, (n, MAX_OBJECTS)),
        object_kind=rng.integers(0, 6, (n, MAX_OBJECTS)),
        object_side=rng.uniform(size=(n, MAX_OBJECTS)) < 0.5,
        object_shape=rng.uniform(size=(n, MAX_OBJECTS, 3)),
        steering_noise=rng.normal(0.0, p.steering_noise, n),
        exposure=p.exposure_gain * rng.uniform(0.9, 1.1, n),
    )
    # labels in the vehicle's frame; then the road as the (mounted) camera sees it
    world = -1.0 if p.left_hand_traffic else 1.0  # left-hand traffic: the rendered world is mirrored
    camera_x_m, camera_yaw_rad = world * p.camera_x_m, world * p.camera_yaw_rad  # in the rendered world
    true_steering = steering_label(params, p)
    params["steering_true"] = (world * true_steering).astype(np.float32)
    params["steering"] = np.clip(p.calibration_gain * params["steering_true"] + p.calibration_offset,
                                 -1.0, 1.0).astype(np.float32)
    unmounted = _wheel_angle_rad(params, p)
    params["x0"] = x0 - camera_x_m
    params["heading"] = heading - camera_yaw_rad
    params["mount_steering"] = (world * (_wheel_angle_rad(params, p) - unmounted) / MAX_STEERING_RAD).astype(np.float32)
    params["mirrored"] = np.full(n, p.left_hand_traffic)
    return params


def _wheel_angle_rad(params: dict[str, np.ndarray], profile: VehicleProfile) -> np.ndarray:
    """Pure-pursuit front-wheel angle towards the lane centre at the lookahead distance."""
    look = params["lookahead"]
    target_lateral_m = (params["x0"] + profile.lane_position * params["width"] + params["heading"] * look
                        + params["k0"] * look ** 2 / 2 + params["k1"] * look ** 3 / 6)
    curvature = 2.0 * target_lateral_m / look ** 2
    return np.arctan(profile.wheelbase_m * curvature)


def steering_label(params: dict[str, np.ndarray], profile: VehicleProfile) -> np.ndarray:
    """True steering in the rendered (right-hand) world: the pure-pursuit wheel angle over
    MAX_STEERING_RAD plus the driver's own noise, in [-1, 1]; params in the vehicle's frame."""
    label = _wheel_angle_rad(params, profile) / MAX_STEERING_RAD + params["steering_noise"]
    return np.clip(label, -1.0, 1.0).astype(np.float32)


def _coverage(distance: np.ndarray, half_width, inverse_pixel_m: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Approximate fraction of a pixel inside a band |offset| < half_width (box-filtered edge).

    inverse_pixel_m is pixels per metre laterally at that pixel's range; a band thinner
    than a pixel gets a proportionally fainter, never aliased, line.
    """
    np.subtract(half_width, distance, out=out)
    out *= inverse_pixel_m
    out += np.float32(0.5)
    return np.clip(out, 0.0, 1.0, out=out)



def _frames(mask: np.ndarray) -> slice | np.ndarray | None:
    """The frames of a batch where mask holds: None for none, a slice for all (so that the
    caller works on views, in place), else their indices."""
    if not mask.any():
        return None
    return slice(None) if mask.all() else np.nonzero(mask)[0]


class SceneRenderer:
    """Renders frames of one profile; reuse it for many batches (assets are built once)."""

    def __init__(self, profile: VehicleProfile, seed: int, image_size: int = 200):
        self.profile = profile
        self.image_size = image_size
        self.render_size = image_size // 2 if image_size >= 128 else image_size
        self.assets = _make_assets(profile, seed, self.render_size)
        centres = np.arange(self.render_size, dtype=np.float32) + 0.5
        self._u = centres[None, None, :] - self.render_size / 2.0
        self._v = centres[None, :, None]

    def render(self, params: dict[str, np.ndarray], out: np.ndarray) -> None:
        """Render len(params['k0']) frames into out (n, 1, S, S) uint8."""
        n = len(params["k0"])
        r = self.render_size
        p = self.profile
        spec = REGIONS[p.region]
        f32 = np.float32
        shape = (n, r, r)

        def col(name: str) -> np.ndarray:
            return params[name].astype(f32)[:, None, None]

        focal = f32(p.focal_fraction * r)
        horizon = (f32(0.42 * r) - focal * np.tan(params["pitch"]).astype(f32))[:, None, None]
        cos_roll, sin_roll = np.cos(col("roll")), np.sin(col("roll"))
        dv = self._v - horizon
        u_rot = cos_roll * self._u + sin_roll * dv
        v_rot = cos_roll * dv - sin_roll * self._u
        ground = v_rot > f32(0.05)
        height = col("height")
        # range z = h f / v'; lateral pixel size z / f = h / v'; both capped at FAR_Z_M
        inverse_pixel_m = np.maximum(v_rot, f32(focal / FAR_Z_M)) / height
        z = focal / inverse_pixel_m
        x = u_rot / inverse_pixel_m
        k0, k1 = col("k0"), col("k1")
        offset = z * k1 * f32(1 / 6)
        offset += k0 * f32(0.5)
        offset *= z
        offset += col("heading")
        offset *= z
        offset += col("x0")
        np.subtract(x, offset, out=offset)  # lateral offset from the road centreline
        distance = np.abs(offset)
        half_width = col("width") * f32(0.5)

        # ground: road surface and roadside, textured in world coordinates; texture fades with range
        mask = TEXTURE_SIZE - 1
        row_raw = ((z + col("tex_phase")) * f32(4.0)).astype(np.int32)
        row = row_raw & mask
        row *= TEXTURE_SIZE
        road_col = (offset * f32(6.0)).astype(np.int32)
        road_col &= mask
        road_col += row
        side_col = (x * f32(1.5)).astype(np.int32)
        side_col &= mask
        side_col += row
        fade = z * f32(1 / 40.0)
        fade += 1
        np.reciprocal(fade, out=fade)
        road = np.take(self.assets.road_texture, road_col, mode="clip")  # in range; "clip" is numpy's fast gather
        road *= fade
        road *= f32(spec["road"] * spec["road_tex"])
        road += f32(spec["road"])
        image = np.take(self.assets.side_texture, side_col, mode="clip")
        image *= fade
        image *= f32(spec["side"] * spec["side_tex"])
        image += f32(spec["side"])
        scratch = np.empty(shape, f32)
        road_cov = _coverage(distance, half_width, inverse_pixel_m, np.empty(shape, f32))
        road -= image
        road *= road_cov
        image += road
        # lane markings: centre line (dashed or solid) and edge lines
        marking = params["marking"]
        line = _coverage(distance, f32(0.08), inverse_pixel_m, road_cov)
        # dashes 4 m long every 16 m (64 texture rows of 0.25 m); dash phase rides on tex_phase
        gap = (row_raw & 63) >= 16
        gap &= (marking == 0)[:, None, None]
        gap |= (marking == 2)[:, None, None]
        line[gap] = 0
        distance -= half_width - f32(0.3)
        np.abs(distance, out=distance)
        edge = _coverage(distance, f32(0.08), inverse_pixel_m, scratch)
        edge *= (marking != 2)[:, None, None]
        np.maximum(line, edge, out=line)
        line *= np.sqrt(fade)
        np.subtract(f32(0.85), image, out=edge)
        edge *= line
        image += edge

        # sky with a gradient, the skyline band (hills, trees, buildings) on the horizon
        light = params["light"]
        sky_top = np.array([0.62, 0.40, 0.05, 0.75], f32)[light][:, None, None]
        sky_low = np.array([0.85, 0.70, 0.08, 0.95], f32)[light][:, None, None]
        sky = np.clip(v_rot * f32(-1 / (0.45 * r)), 0, 1)
        sky *= sky_top - sky_low
        sky += sky_low
        idx = u_rot.astype(np.int32)
        idx += (params["skyline_offset"] + (params["heading"] * focal).astype(np.int32))[:, None, None]
        idx &= SKYLINE_SIZE - 1
        band = np.take(self.assets.skyline_down, idx, mode="clip") < v_rot
        band_int = np.take(self.assets.skyline_texture, idx, mode="clip")
        band_int += 1
        band_int *= f32(spec["band_int"])
        np.copyto(sky, band_int, where=band)
        above = ~ground
        np.copyto(image, sky, where=above)
        np.copyto(z, f32(FAR_Z_M * 2), where=above)

        # roadside objects, drawn as billboards (with their depth, for fog and headlights)
        self._draw_objects(params, image, z, horizon[:, 0, 0], float(focal))

        # light: ambient level, headlights at night, sun glare; exposure
        ambient = np.array([1.0, 0.62, 0.12, 0.95], f32)[light][:, None, None]
        image *= ambient * col("exposure")
        # (a vehicle drives one condition, so these usually take the whole batch: in place, no copies)
        night = _frames(light == 2)
        if night is not None:  # headlights light the ground (x 8.5 at the bumper, falling off with range)
            spread = f32(0.3) * z[night]
            spread += f32(1.5)
            headlight = np.divide(x[night], spread, out=spread)
            np.square(headlight, out=headlight)
            headlight += z[night] * f32(1 / 25.0)
            np.negative(headlight, out=headlight)
            np.exp(headlight, out=headlight)
            headlight *= f32(7.5)
            headlight *= ground[night]
            headlight += 1
            image[night] *= headlight
        fog = _frames(params["fog_m"] < 1e8)
        light_fog = np.array([0.75, 0.50, 0.10, 0.80], f32)[light]
        if fog is not None:
            transmission = np.divide(z[fog], -col("fog_m")[fog])
            np.exp(transmission, out=transmission)
            veil = light_fog[fog][:, None, None]
            foggy = image[fog]
            foggy -= veil
            foggy *= transmission
            foggy += veil
            image[fog] = foggy
        rain_at = _frames(params["rain"] > 0)
        if rain_at is not None:
            rain = self.assets.rain
            offsets = params["rain_offset"][rain_at]
            rows = (offsets[:, 0, None] + np.arange(r)) % rain.shape[0]
            cols = (offsets[:, 1, None] + np.arange(r)) % rain.shape[1]
            strength = params["rain"][rain_at].astype(f32)[:, None, None]
            streaks = np.take(rain, rows[:, :, None] * rain.shape[1] + cols[:, None, :], mode="clip")
            streaks *= f32(0.35)
            streaks += f32(0.15)
            streaks *= strength
            rainy = image[rain_at]
            rainy *= 1 - f32(0.3) * strength
            rainy += streaks
            image[rain_at] = rainy
        glare_idx = np.nonzero(params["glare"] > 0)[0]
        if len(glare_idx):
            sun_u = (params["sun_u"][glare_idx].astype(f32) - 0.5) * r
            sun_v = horizon[glare_idx] - f32(0.06 * r)
            dist2 = (np.square(self._u - sun_u[:, None, None]) + np.square(self._v - sun_v)) / f32((0.18 * r) ** 2)
            strength = params["glare"][glare_idx].astype(f32)[:, None, None]
            image[glare_idx] += strength * (np.exp(-dist2) * f32(0.8) + f32(0.12))
        image += self.assets.noise[params["noise_index"]]  # whole frames: a cheap block gather
        image *= f32(255.0)
        image += f32(0.5)
        np.clip(image, 0.0, 255.0, out=image)
        low = image.astype(np.uint8)
        size = self.image_size
        for i in range(n):
            frame = low[i]
            if params["blur"][i] > 0:
                frame = cv2.GaussianBlur(frame, (0, 0), float(params["blur"][i]))
            if r == size:
                out[i, 0] = frame
            else:
                cv2.resize(frame, (size, size), dst=out[i, 0], interpolation=cv2.INTER_LINEAR)
        mirrored = np.nonzero(params["mirrored"])[0] if "mirrored" in params else ()
        for i in mirrored:  # left-hand traffic: the world seen in a mirror (labels already negated)
            out[i, 0] = out[i, 0, :, ::-1].copy()

    def _draw_objects(self, params, image: np.ndarray, depth: np.ndarray, horizon: np.ndarray, focal: float) -> None:
        kinds = REGIONS[self.profile.region]["objects"]
        r = self.render_size
        counts = params["n_objects"]
        for i in np.nonzero(counts)[0]:
            k0, k1, x0, psi = (float(params[key][i]) for key in ("k0", "k1", "x0", "heading"))
            width, height_cam = float(params["width"][i]), float(params["height"][i])
            for j in np.argsort(-params["object_z"][i, :counts[i]]):  # far first: near ones paint over
                z = float(params["object_z"][i, j])
                kind = kinds[int(params["object_kind"][i, j]) % len(kinds)]
                side = 1.0 if params["object_side"][i, j] else -1.0
                a, b, c = (float(v) for v in params["object_shape"][i, j])
                centre = x0 + z * (psi + z * (k0 * 0.5 + z * k1 / 6))
                if kind == "car":
                    lateral, obj_w, obj_h, shade = centre + 0.25 * width * side, 1.8, 1.5, 0.12
                elif kind == "building":
                    lateral = centre + side * (width * 0.5 + 4 + 6 * a)
                    obj_w, obj_h, shade = 6 + 9 * b, 6 + 19 * c, 0.2 + 0.4 * a
                elif kind == "tree":
                    lateral = centre + side * (width * 0.5 + 1.5 + 6.5 * a)
                    obj_w, obj_h, shade = 0.3 + 0.3 * b, 4 + 5 * c, 0.12
                else:  # pole
                    lateral, obj_w, obj_h, shade = centre + side * (width * 0.5 + 0.8), 0.15, 3.5, 0.5
                u = r / 2 + focal * lateral / z
                v_bottom = horizon[i] + focal * height_cam / z
                half_w = max(0.5, 0.5 * focal * obj_w / z)
                top = v_bottom - focal * obj_h / z
                if u + half_w < 0 or u - half_w >= r or v_bottom < 0 or top >= r:
                    continue
                p1, p2 = (int(u - half_w), int(top)), (int(u + half_w), int(v_bottom))
                cv2.rectangle(image[i], p1, p2, shade, -1)
                cv2.rectangle(depth[i], p1, p2, z, -1)
                if kind == "tree":
                    radius = max(1, int(focal * obj_h * 0.3 / z))
                    cv2.circle(image[i], (int(u), int(top)), radius, 0.18, -1)
                    cv2.circle(depth[i], (int(u), int(top)), radius, z, -1)
                elif kind == "car":
                    window = (int(u - half_w * 0.8), int(top + (v_bottom - top) * 0.15))
                    cv2.rectangle(image[i], window, (int(u + half_w * 0.8), int(top + (v_bottom - top) * 0.45)),
                                  0.35, -1)


FACTORS = ("vehicle", "steering_true", "mount_steering", "mirrored", "light", "weather", "road_type")
"""Per-frame facts the generator stores beside each split (`<split>_factors.npy`, float32 columns
in this order) so that `fedcdl data inspect` can score every axis from the frames themselves:
the vehicle that recorded the frame, its true steering (labels minus calibration), the steering
its camera mount fakes, whether its world is mirrored, and its light, weather and road type
(indices into LIGHTS, WEATHERS, and straight / arc / S-bend)."""


def render_frames(profile: VehicleProfile, renderer: SceneRenderer, rng: np.random.Generator,
                  n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """n frames (n, 1, S, S) uint8, their calibrated steering labels (n,) float32 and their
    FACTORS (n, len(FACTORS)) float32."""
    params = sample_frame_parameters(profile, rng, n)
    images = np.empty((n, 1, renderer.image_size, renderer.image_size), np.uint8)
    renderer.render(params, images)
    factors = np.stack([np.full(n, profile.silo), params["steering_true"], params["mount_steering"],
                        params["mirrored"], params["light"], params["weather"], params["road_type"]],
                       axis=1).astype(np.float32)
    return images, params["steering"], factors


def brightness(images: np.ndarray) -> np.ndarray:
    """Mean pixel value of each frame in [0, 1]."""
    flat = images.reshape(len(images), -1)
    return flat.mean(axis=1, dtype=np.float64).astype(np.float32) / 255.0

