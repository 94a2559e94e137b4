"""Deployment variations of the keyframe env: distractors, shifted cameras, noisy depth.

A :class:`Variation` changes what a :class:`~uatorchrl.envs.keyframe_env.ManiSkillKeyframeEnv`
shows or holds, never the task: up to three parts, each off (``None``) by default.

* :class:`DistractorSpec`: extra objects (cubes, spheres, pegs; other colours and sizes) built
  into the ManiSkill scene -- rendered, collidable, dynamic -- and placed on the table at free
  poses, away from the task's objects, the corridors between them and the robot base.
* :class:`CameraShift`: each camera moved and turned per episode, by up to
  ``translation_cm`` and ``rotation_deg``. ``calibrated=True`` (default): the cloud is still
  expressed with the true camera pose, so the same world is seen from elsewhere;
  ``calibrated=False``: the cloud is expressed with the nominal pose (a stale calibration), so
  each camera's points move rigidly by the camera's error.
* :class:`DepthNoise`: Gaussian noise along each pixel's ray (range noise, in the camera frame)
  and a fraction of points dropped (marked invalid, as pixels with no hit are).

Every random draw comes from its own :func:`variation_rng`, seeded by the episode seed and a
fixed per-part salt (:data:`SALTS`): a variation is reproducible per episode seed, independent
of the task's own randomness and of the other parts, and a part that is off draws nothing, so
the nominal episode is bit-identical to an env without the option.

Named presets (:data:`VARIATIONS`, :func:`get_variation`) scale one default part by a
magnitude; ``"+"`` combines them.

Examples:
    >>> v = get_variation("camera_shift", magnitude=2.0)
    >>> v.camera_shift.translation_cm, v.camera_shift.rotation_deg
    (6.0, 6.0)
    >>> get_variation("distractors+depth_noise").parts()
    ('distractors', 'depth_noise')
    >>> resolve_variation(None) is None and resolve_variation(Variation()) is None
    True
    >>> resolve_variation({"preset": "depth_noise", "magnitude": 0.5}).depth_noise.sigma_m
    0.0015
    >>> DepthNoise(drop_fraction=1.5)
    Traceback (most recent call last):
    ...
    ValueError: DepthNoise.drop_fraction must lie in [0, 1), got 1.5: e.g. drop_fraction=0.05
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "DISTRACTOR_COLOURS",
    "DISTRACTOR_KINDS",
    "DISTRACTOR_PREFIX",
    "SALTS",
    "VARIATIONS",
    "CameraShift",
    "DepthNoise",
    "Distractor",
    "DistractorSpec",
    "Variation",
    "apply_depth_noise",
    "draw_camera_offset",
    "draw_distractors",
    "get_variation",
    "place_distractors",
    "resolve_variation",
    "rotation_angle_deg",
    "shifted_pose",
    "variation_names",
    "variation_rng",
]

SALTS: dict[str, int] = {
    "distractors": 0x0D157AC7,
    "placement": 0x0915CE00,
    "camera_shift": 0x0CA3E7A5,
    "depth_noise": 0x0DE97E00,
}
"""Per-part salts of :func:`variation_rng` (fixed: changing one changes every varied episode)."""

DISTRACTOR_KINDS = ("cube", "sphere", "peg")
"""Distractor shapes: a cube of edge ``size``, a sphere of diameter ``size``, a peg (a box
``2.5 size`` long with a square ``size / 2`` section) lying on the table."""

DISTRACTOR_COLOURS: dict[str, tuple[float, float, float]] = {
    "yellow": (0.95, 0.80, 0.10),
    "purple": (0.50, 0.20, 0.70),
    "cyan": (0.10, 0.70, 0.80),
    "magenta": (0.85, 0.15, 0.60),
    "black": (0.08, 0.08, 0.08),
}
"""Named distractor colours (RGB): none is a colour the tasks' instructions name (red, green,
blue, orange, white, grey)."""

DISTRACTOR_PREFIX = "distractor_"
"""Distractor actors are named ``distractor_<i>``."""

DEFAULT_DISTRACTOR_AREA = (-0.30, -0.35, 0.35, 0.35)
"""``(xmin, ymin, xmax, ymax)`` of the table area distractors may take (world frame, metres),
intersected with the task's scene bounds: in front of the robot (its base is at x = -0.615),
inside the table top (x <= 0.47) and in both cameras' view."""


def _fail(cls: str, name: str, value: Any, why: str, fix: str) -> None:
    raise ValueError(f"{cls}.{name} {why}, got {value!r}: e.g. {fix}")


def _pair(cls: str, name: str, value: Any, fix: str) -> tuple[float, float]:
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError):
        _fail(cls, name, value, "must be a (min, max) pair of numbers", fix)
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        _fail(cls, name, value, "must be a finite (min, max) pair with min <= max", fix)
    return lo, hi


def _finite_nonneg(cls: str, name: str, value: Any, fix: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = float("nan")
    if not math.isfinite(x) or x < 0:
        _fail(cls, name, value, "must be a finite number >= 0", fix)
    return x


def _rgb(value: Any) -> tuple[float, float, float]:
    if isinstance(value, str):
        if value not in DISTRACTOR_COLOURS:
            raise ValueError(
                f"DistractorSpec.colours: unknown colour {value!r}; use one of "
                f"{sorted(DISTRACTOR_COLOURS)} or an (r, g, b) triple in [0, 1]"
            )
        return DISTRACTOR_COLOURS[value]
    try:
        rgb = tuple(float(x) for x in value)
    except (TypeError, ValueError):
        rgb = ()
    if len(rgb) != 3 or not all(0.0 <= x <= 1.0 for x in rgb):
        raise ValueError(
            f"DistractorSpec.colours: {value!r} is neither a colour name "
            f"({sorted(DISTRACTOR_COLOURS)}) nor an (r, g, b) triple in [0, 1]"
        )
    return rgb


@dataclass(frozen=True)
class DistractorSpec:
    """Extra objects on the table: how many, which shapes, sizes and colours, how far away.

    Args:
        count: ``(min, max)`` distractors per episode (drawn uniformly, both included; at most
            16).
        kinds: shapes to draw from (:data:`DISTRACTOR_KINDS`).
        size_m: ``(min, max)`` of the characteristic size in metres (cube edge, sphere
            diameter; a peg is ``2.5 size`` long).
        colours: colour names (:data:`DISTRACTOR_COLOURS`) or ``(r, g, b)`` triples in [0, 1].
        clearance_m: free gap in metres between a distractor's footprint and each task
            object's box (and the corridor between two task objects).
        robot_clearance_m: minimum xy distance in metres from the robot base to a distractor's
            footprint.
        area: ``(xmin, ymin, xmax, ymax)`` table area for distractors, or ``None`` for
            :data:`DEFAULT_DISTRACTOR_AREA`; either is intersected with the task's scene bounds.

    Examples:
        >>> DistractorSpec(count=(2, 2)).count
        (2, 2)
        >>> DistractorSpec(kinds=("pyramid",))
        Traceback (most recent call last):
        ...
        ValueError: DistractorSpec.kinds must be a non-empty subset of ('cube', 'sphere', 'peg'), got ('pyramid',): e.g. kinds=('cube', 'sphere')
    """

    count: tuple[int, int] = (1, 4)
    kinds: tuple[str, ...] = DISTRACTOR_KINDS
    size_m: tuple[float, float] = (0.025, 0.05)
    colours: tuple[Any, ...] = tuple(DISTRACTOR_COLOURS)
    clearance_m: float = 0.06
    robot_clearance_m: float = 0.30
    area: tuple[float, float, float, float] | None = None

    def __post_init__(self) -> None:
        cls = "DistractorSpec"
        lo, hi = _pair(cls, "count", self.count, "count=(1, 4)")
        if lo != int(lo) or hi != int(hi) or lo < 0 or hi > 16:
            _fail(cls, "count", self.count, "must be integers with 0 <= min <= max <= 16", "(1, 4)")
        object.__setattr__(self, "count", (int(lo), int(hi)))
        kinds = (self.kinds,) if isinstance(self.kinds, str) else tuple(self.kinds)
        if not kinds or any(k not in DISTRACTOR_KINDS for k in kinds):
            _fail(
                cls,
                "kinds",
                kinds,
                f"must be a non-empty subset of {DISTRACTOR_KINDS}",
                "kinds=('cube', 'sphere')",
            )
        object.__setattr__(self, "kinds", kinds)
        size = _pair(cls, "size_m", self.size_m, "size_m=(0.025, 0.05)")
        if size[0] < 0.005 or size[1] > 0.15:
            _fail(cls, "size_m", self.size_m, "must lie in [0.005, 0.15] m", "size_m=(0.025, 0.05)")
        object.__setattr__(self, "size_m", size)
        colours = (self.colours,) if isinstance(self.colours, str) else tuple(self.colours)
        if not colours:
            _fail(cls, "colours", colours, "must name at least one colour", "colours=('yellow',)")
        for c in colours:
            _rgb(c)
        object.__setattr__(
            self,
            "colours",
            tuple(c if isinstance(c, str) else tuple(map(float, c)) for c in colours),
        )
        for name in ("clearance_m", "robot_clearance_m"):
            object.__setattr__(
                self, name, _finite_nonneg(cls, name, getattr(self, name), f"{name}=0.05")
            )
        if self.area is not None:
            try:
                area = tuple(float(x) for x in self.area)
            except (TypeError, ValueError):
                area = ()
            if len(area) != 4 or not (area[0] < area[2] and area[1] < area[3]):
                _fail(
                    cls,
                    "area",
                    self.area,
                    "must be (xmin, ymin, xmax, ymax) with xmin < xmax and ymin < ymax",
                    "area=(-0.3, -0.35, 0.35, 0.35)",
                )
            object.__setattr__(self, "area", area)


@dataclass(frozen=True)
class CameraShift:
    """Each camera moved and turned per episode.

    Per camera and episode: a translation of the eye in a uniformly random direction, of a
    length uniform in ``[0, translation_cm]``, and a rotation about the camera centre around a
    uniformly random axis, by an angle uniform in ``[0, rotation_deg]`` (so the viewing
    direction turns by at most that).

    Args:
        translation_cm: largest eye displacement (cm).
        rotation_deg: largest rotation (degrees).
        calibrated: ``True``: the world-frame cloud uses the true (shifted) camera pose;
            ``False``: it uses the nominal pose, as with a stale extrinsic calibration, so the
            camera's points move rigidly by ``T_nominal @ inv(T_true)``.
    """

    translation_cm: float = 3.0
    rotation_deg: float = 3.0
    calibrated: bool = True

    def __post_init__(self) -> None:
        for name, fix, top in (
            ("translation_cm", "translation_cm=3", 50),
            ("rotation_deg", "rotation_deg=3", 45),
        ):
            x = _finite_nonneg("CameraShift", name, getattr(self, name), fix)
            if x > top:
                _fail(
                    "CameraShift",
                    name,
                    x,
                    f"must be <= {top} (the cameras must still see the table)",
                    fix,
                )
            object.__setattr__(self, name, x)
        if not isinstance(self.calibrated, (bool, np.bool_)):
            _fail(
                "CameraShift", "calibrated", self.calibrated, "must be a bool", "calibrated=False"
            )
        object.__setattr__(self, "calibrated", bool(self.calibrated))


@dataclass(frozen=True)
class DepthNoise:
    """Noisy depth: range noise along each pixel's ray and dropped points.

    Args:
        sigma_m: standard deviation (metres) of the Gaussian noise added to each point's
            distance from its camera, along the ray (the camera frame's range).
        drop_fraction: probability that a point is dropped (marked invalid: zero xyz and rgb,
            ``valid`` false, as pixels that hit nothing).
    """

    sigma_m: float = 0.003
    drop_fraction: float = 0.05

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "sigma_m", _finite_nonneg("DepthNoise", "sigma_m", self.sigma_m, "sigma_m=0.003")
        )
        try:
            drop = float(self.drop_fraction)
        except (TypeError, ValueError):
            drop = float("nan")
        if not 0.0 <= drop < 1.0:
            _fail(
                "DepthNoise",
                "drop_fraction",
                self.drop_fraction,
                "must lie in [0, 1)",
                "drop_fraction=0.05",
            )
        object.__setattr__(self, "drop_fraction", drop)


_PARTS = {"distractors": DistractorSpec, "camera_shift": CameraShift, "depth_noise": DepthNoise}


@dataclass(frozen=True)
class Variation:
    """What a keyframe env varies; each part off (``None``) by default.

    Args:
        distractors: extra objects, or ``None``.
        camera_shift: per-episode camera pose perturbation, or ``None``.
        depth_noise: noisy depth, or ``None``.
        name: a label for reports (presets set e.g. ``"camera_shift@1"``).
    """

    distractors: DistractorSpec | None = None
    camera_shift: CameraShift | None = None
    depth_noise: DepthNoise | None = None
    name: str = field(default="custom")

    def __post_init__(self) -> None:
        for part, cls in _PARTS.items():
            value = getattr(self, part)
            if isinstance(value, Mapping):
                object.__setattr__(self, part, _from_mapping(cls, value, f"Variation.{part}"))
            elif value is not None and not isinstance(value, cls):
                raise TypeError(
                    f"Variation.{part} must be a {cls.__name__}, a dict of its fields or None, "
                    f"got {type(value).__name__}"
                )

    def parts(self) -> tuple[str, ...]:
        """The names of the parts that are on."""
        return tuple(p for p in _PARTS if getattr(self, p) is not None)

    @property
    def is_off(self) -> bool:
        """Whether nothing varies (the env is the nominal one)."""
        return not self.parts()

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able data (what episode and demo metadata record);
        :func:`resolve_variation` reads it back."""
        return json_ready(dataclasses.asdict(self))


def json_ready(obj: Any) -> Any:
    """Tuples as lists, recursively (JSON's view of a :meth:`Variation.to_dict`)."""
    if isinstance(obj, Mapping):
        return {k: json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_ready(v) for v in obj]
    return obj


def _from_mapping(cls: type, data: Mapping[str, Any], where: str):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; the fields are {sorted(names)}")
    return cls(**dict(data))


# ---------------------------------------------------------------------- presets
def _distractors(m: float) -> Variation:
    return Variation(distractors=DistractorSpec(count=(1, max(1, round(4 * m)))))


def _camera_shift(m: float) -> Variation:
    return Variation(camera_shift=CameraShift(translation_cm=3.0 * m, rotation_deg=3.0 * m))


def _stale_calibration(m: float) -> Variation:
    return Variation(
        camera_shift=CameraShift(translation_cm=3.0 * m, rotation_deg=3.0 * m, calibrated=False)
    )


def _depth_noise(m: float) -> Variation:
    return Variation(depth_noise=DepthNoise(sigma_m=0.003 * m, drop_fraction=1.0 - 0.95**m))


VARIATIONS: dict[str, Callable[[float], Variation]] = {
    "distractors": _distractors,
    "camera_shift": _camera_shift,
    "stale_calibration": _stale_calibration,
    "depth_noise": _depth_noise,
}
"""Named presets, ``name -> f(magnitude)``. At magnitude ``m``: ``distractors``: 1 to
``round(4 m)`` (at least 1) objects; ``camera_shift``: up to ``3 m`` cm and ``3 m`` degrees,
calibrated; ``stale_calibration``: the same shift with the nominal extrinsics kept;
``depth_noise``: ``sigma = 3 m`` mm, ``drop_fraction = 1 - 0.95^m`` (0.05 at ``m = 1``)."""


def variation_names() -> tuple[str, ...]:
    """The preset names, in registry order (``"+"`` combines them: ``"distractors+depth_noise"``)."""
    return tuple(VARIATIONS)


def get_variation(name: str, magnitude: float = 1.0) -> Variation:
    """A named preset (or several joined by ``"+"``) at a magnitude.

    Args:
        name: a key of :data:`VARIATIONS`, or several joined by ``"+"`` (each part at most once).
        magnitude: scales the preset (1: its default strength); must be > 0.

    Raises:
        KeyError: an unknown name (the message lists the presets).
        ValueError: a magnitude that is not a finite number > 0, or a part named twice.
    """
    try:
        m = float(magnitude)
    except (TypeError, ValueError):
        m = float("nan")
    if not math.isfinite(m) or m <= 0:
        raise ValueError(
            f"variation magnitude must be a finite number > 0, got {magnitude!r}: e.g. "
            "magnitude=1 (or no variation: preset null)"
        )
    merged: dict[str, Any] = {}
    names = [n.strip() for n in str(name).split("+")]
    for n in names:
        if n not in VARIATIONS:
            raise KeyError(
                f"unknown variation preset {n!r}; the presets are {', '.join(VARIATIONS)} "
                "(joined by '+' to combine them)"
            )
        for part in VARIATIONS[n](m).parts():
            if part in merged:
                raise ValueError(f"variation {name!r} sets {part} twice; keep one of its presets")
            merged[part] = getattr(VARIATIONS[n](m), part)
    return Variation(**merged, name=f"{'+'.join(names)}@{m:g}")


def resolve_variation(value: Any) -> Variation | None:
    """Any way of naming a variation -> a :class:`Variation`, or ``None`` when nothing varies.

    Accepts ``None``; a :class:`Variation`; a preset name (``"distractors"``,
    ``"camera_shift+depth_noise"``); a mapping or object with ``preset`` (``None``: off) and
    ``magnitude`` (the config's ``variation`` group); or a :meth:`Variation.to_dict` mapping.

    Raises:
        KeyError, ValueError, TypeError: an unknown preset, a bad field, a value of another type.
    """
    if value is None:
        return None
    if isinstance(value, Variation):
        v = value
    elif isinstance(value, str):
        v = get_variation(value)
    elif isinstance(value, Mapping) and ("preset" in value or "magnitude" in value):
        extra = sorted(set(value) - {"preset", "magnitude"})
        if extra:
            raise ValueError(f"a variation preset takes preset and magnitude, not {extra}")
        if value.get("preset") is None:
            return None
        v = get_variation(value["preset"], value.get("magnitude", 1.0))
    elif isinstance(value, Mapping):
        v = _from_mapping(Variation, value, "variation")
    elif hasattr(value, "preset") and hasattr(value, "magnitude"):
        if value.preset is None:
            return None
        v = get_variation(value.preset, value.magnitude)
    else:
        raise TypeError(
            f"a variation is None, a preset name ({', '.join(VARIATIONS)}), a Variation or a "
            f"dict; got {type(value).__name__}"
        )
    return None if v.is_off else v


# ---------------------------------------------------------------------- randomness
def variation_rng(episode_seed: int, salt: int, *extra: int) -> np.random.Generator:
    """The generator of one variation part in one episode: seeded by ``(salt, episode_seed,
    *extra)`` only (``extra``: e.g. the keyframe index of a depth-noise draw).

    Examples:
        >>> a = variation_rng(7, SALTS["camera_shift"]).random()
        >>> a == variation_rng(7, SALTS["camera_shift"]).random() != variation_rng(8, SALTS["camera_shift"]).random()
        True
    """
    words = [int(salt), int(episode_seed), *(int(x) for x in extra)]
    return np.random.default_rng([w % 2**64 for w in words])


# ---------------------------------------------------------------------- distractors
@dataclass(frozen=True)
class Distractor:
    """One drawn distractor: shape, size, colour (its pose is drawn once the task is placed).

    ``half_extents`` are the half sizes of its box (or the sphere's radius on every axis) in its
    own frame; ``radius`` is the xy radius of its footprint for any yaw.
    """

    kind: str
    size_m: float
    colour: str | tuple[float, float, float]
    rgb: tuple[float, float, float]

    @property
    def half_extents(self) -> tuple[float, float, float]:
        s = self.size_m
        if self.kind == "peg":
            return (1.25 * s, 0.25 * s, 0.25 * s)
        return (s / 2, s / 2, s / 2)

    @property
    def radius(self) -> float:
        if self.kind == "sphere":
            return self.size_m / 2
        hx, hy, _ = self.half_extents
        return math.hypot(hx, hy)


def draw_distractors(spec: DistractorSpec, rng: np.random.Generator) -> list[Distractor]:
    """How many distractors, and each one's kind, size and colour.

    Examples:
        >>> ds = draw_distractors(DistractorSpec(count=(3, 3), kinds=("cube",)), variation_rng(0, 1))
        >>> [d.kind for d in ds], all(0.025 <= d.size_m <= 0.05 for d in ds)
        (['cube', 'cube', 'cube'], True)
    """
    n = int(rng.integers(spec.count[0], spec.count[1] + 1))
    out = []
    for _ in range(n):
        kind = spec.kinds[int(rng.integers(len(spec.kinds)))]
        size = float(rng.uniform(*spec.size_m))
        colour = spec.colours[int(rng.integers(len(spec.colours)))]
        out.append(Distractor(kind, size, colour, _rgb(colour)))
    return out


def _box_distance(xy: np.ndarray, box: Sequence[float]) -> float:
    dx = max(box[0] - xy[0], 0.0, xy[0] - box[2])
    dy = max(box[1] - xy[1], 0.0, xy[1] - box[3])
    return math.hypot(dx, dy)


def _segment_distance(xy: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = 0.0 if not ab.any() else float(np.clip(np.dot(xy - a, ab) / np.dot(ab, ab), 0.0, 1.0))
    return float(np.linalg.norm(xy - (a + t * ab)))


def place_distractors(
    distractors: Sequence[Distractor],
    spec: DistractorSpec,
    area: Sequence[float],
    keepout: Sequence[Sequence[float]],
    robot_xy: Sequence[float],
    rng: np.random.Generator,
    tries: int = 200,
) -> list[tuple[float, float, float] | None]:
    """Rejection-sample a free ``(x, y, yaw)`` on the table for each distractor, in order.

    A pose is free when the distractor's footprint (a disc of radius ``d.radius``) lies inside
    ``area``, at least ``spec.clearance_m`` from each task object's xy box in ``keepout``, as
    far from the segment between every two box centres (the corridor along which one is carried
    to the other) plus the smaller box's half-diagonal (what the carried object sweeps), at
    least ``spec.robot_clearance_m`` from ``robot_xy``, and 1 cm from the distractors placed
    before it. ``None`` where ``tries`` candidates all failed.

    Args:
        distractors: from :func:`draw_distractors`.
        spec: the clearances.
        area: ``(xmin, ymin, xmax, ymax)`` the centres are drawn from.
        keepout: task objects' xy boxes ``(xmin, ymin, xmax, ymax)``.
        robot_xy: the robot base position.
        rng: the generator (:func:`variation_rng` with ``SALTS["placement"]``).
        tries: candidates per distractor.

    Examples:
        >>> spec = DistractorSpec(count=(2, 2), kinds=("cube",), size_m=(0.04, 0.04))
        >>> ds = draw_distractors(spec, variation_rng(0, 1))
        >>> poses = place_distractors(ds, spec, (-0.3, -0.3, 0.3, 0.3), [(-0.05, -0.05, 0.05, 0.05)],
        ...                           (-0.615, 0.0), variation_rng(0, 2))
        >>> all(max(abs(x), abs(y)) > 0.05 + 0.06 for x, y, _ in poses)
        True
    """
    centres = [np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2]) for b in keepout]
    half = [math.hypot(b[2] - b[0], b[3] - b[1]) / 2 for b in keepout]
    corridors = [
        (centres[i], centres[j], min(half[i], half[j]))
        for i in range(len(centres))
        for j in range(i + 1, len(centres))
    ]
    robot = np.asarray(robot_xy, dtype=np.float64)[:2]
    placed: list[tuple[np.ndarray, float]] = []
    out: list[tuple[float, float, float] | None] = []
    for d in distractors:
        r = d.radius
        lo = np.array([area[0] + r, area[1] + r])
        hi = np.array([area[2] - r, area[3] - r])
        pose = None
        if (lo <= hi).all():
            for _ in range(int(tries)):
                xy = rng.uniform(lo, hi)
                yaw = float(rng.uniform(-math.pi, math.pi))
                gap = r + spec.clearance_m
                if any(_box_distance(xy, b) < gap for b in keepout):
                    continue
                if any(_segment_distance(xy, a, b) < gap + w for a, b, w in corridors):
                    continue
                if np.linalg.norm(xy - robot) < r + spec.robot_clearance_m:
                    continue
                if any(np.linalg.norm(xy - p) < r + q + 0.01 for p, q in placed):
                    continue
                pose = (float(xy[0]), float(xy[1]), yaw)
                placed.append((xy, r))
                break
        out.append(pose)
    return out


def distractor_area(spec: DistractorSpec, scene_bounds: Sequence[float]) -> tuple[float, ...]:
    """``spec.area`` (or :data:`DEFAULT_DISTRACTOR_AREA`) within the scene bounds' xy.

    Examples:
        >>> distractor_area(DistractorSpec(), (-0.55, -0.45, -0.05, 0.55, 0.65, 1.05))
        (-0.3, -0.35, 0.35, 0.35)
        >>> distractor_area(DistractorSpec(), (-0.3, -0.375, -0.05, 0.45, 0.375, 0.7))
        (-0.3, -0.35, 0.35, 0.35)
    """
    a = spec.area or DEFAULT_DISTRACTOR_AREA
    b = scene_bounds
    return (max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[3]), min(a[3], b[4]))


# ---------------------------------------------------------------------- cameras
def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def draw_camera_offset(
    shift: CameraShift, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, float]:
    """One camera's ``(translation [3] in metres, rotation axis [3], angle in radians)``.

    Examples:
        >>> t, axis, angle = draw_camera_offset(CameraShift(2.0, 4.0), variation_rng(0, 3))
        >>> bool(np.linalg.norm(t) <= 0.02 and 0 <= angle <= np.radians(4.0))
        True
    """
    direction = _unit(rng)
    length = float(rng.uniform(0.0, shift.translation_cm / 100.0))
    axis = _unit(rng)
    angle = float(rng.uniform(0.0, math.radians(shift.rotation_deg)))
    return direction * length, axis, angle


def shifted_pose(
    p: Sequence[float],
    q: Sequence[float],
    translation: Sequence[float],
    axis: Sequence[float],
    angle: float,
) -> tuple[np.ndarray, np.ndarray]:
    """A camera pose ``(p, q wxyz)`` moved by ``translation`` and turned by ``angle`` about
    ``axis`` (world frame) around its own centre.

    Examples:
        >>> p, q = shifted_pose([0, 0, 1], [1, 0, 0, 0], [0.01, 0, 0], [0, 0, 1], np.radians(90))
        >>> np.round(p, 3).tolist(), round(rotation_angle_deg([1, 0, 0, 0], q), 6)
        ([0.01, 0.0, 1.0], 90.0)
    """
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    dq = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])
    q2 = _quat_mul(dq, np.asarray(q, dtype=np.float64))
    return np.asarray(p, dtype=np.float64) + np.asarray(
        translation, dtype=np.float64
    ), q2 / np.linalg.norm(q2)


def rotation_angle_deg(q1: Sequence[float], q2: Sequence[float]) -> float:
    """The angle (degrees) of the rotation between two orientations (quaternions wxyz)."""
    a = np.asarray(q1, dtype=np.float64)
    b = np.asarray(q2, dtype=np.float64)
    c = abs(float(np.dot(a / np.linalg.norm(a), b / np.linalg.norm(b))))
    return math.degrees(2 * math.acos(min(1.0, c)))


def pose_matrix(p: Sequence[float], q: Sequence[float]) -> np.ndarray:
    """The 4x4 homogeneous matrix of a pose ``(p, q wxyz)``."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = np.asarray(p, dtype=np.float64)
    return m


# ---------------------------------------------------------------------- depth
def apply_depth_noise(
    xyz: np.ndarray,
    valid: np.ndarray,
    origins: np.ndarray,
    noise: DepthNoise,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Range noise along each ray and dropped points, for a world-frame cloud.

    Each point moves by ``eps ~ N(0, sigma_m^2)`` along the unit ray from its camera centre
    (``origins``, one row per point); each is dropped with probability ``drop_fraction``. The
    draws do not depend on the cloud (``N`` normals, then ``N`` uniforms), so a seed gives the
    same noise whatever the scene.

    Returns:
        ``(xyz, valid)``: the moved points (in ``xyz``'s float type, at least float32) and
        ``valid`` without the dropped ones.

    Examples:
        >>> xyz = np.tile([[0.0, 0.0, 1.0]], (4000, 1)); origins = np.zeros((4000, 3))
        >>> out, keep = apply_depth_noise(xyz, np.ones(4000, bool), origins,
        ...                               DepthNoise(0.01, 0.25), variation_rng(0, 4))
        >>> bool(abs(out[:, 2].std() - 0.01) < 1e-3 and abs(1 - keep.mean() - 0.25) < 0.03)
        True
        >>> bool(np.abs(out[:, :2]).max() == 0)  # along the ray only
        True
    """
    n = len(xyz)
    eps = rng.standard_normal(n) * noise.sigma_m
    drop = rng.random(n) < noise.drop_fraction
    pts = np.asarray(xyz, dtype=np.float64)
    ray = pts - np.asarray(origins, dtype=np.float64)
    norm = np.linalg.norm(ray, axis=1, keepdims=True)
    ray = np.divide(ray, norm, out=np.zeros_like(ray), where=norm > 0)
    moved = (pts + eps[:, None] * ray).astype(np.result_type(np.asarray(xyz).dtype, np.float32))
    return moved, np.asarray(valid, dtype=bool) & ~drop
