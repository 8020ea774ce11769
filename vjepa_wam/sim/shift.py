"""Distribution shifts in LIBERO-Plus's seven categories: seeded levels, their draws, listings and tables.

A :class:`Shift` names a category (LIBERO-Plus's short names, ``vjepa_wam.sim.libero_plus.CATEGORIES``), a level
(1-3, growing magnitude) and a seed.  It travels in an episode's ``env_kwargs`` (``{"shift": shift.to_dict()}``), so
every episode of one (category, level) reuses one simulator, and the simulator draws the episode's concrete
perturbation from ``(shift seed, category, level, episode seed)``: the same episode always sees the same shift, and
another shift seed draws new ones.  What each category changes (and only that):

==========  ===========================================================================================================
camera      the front camera: moved by exactly ``CAMERA_MOVE_M[level]`` in a random direction and turned by
            ``CAMERA_TURN_DEG[level]`` about a random axis (pixels change, the state does not)
robot_init  the arm's initial joints (each offset by ``JOINT_OFFSET_RAD[level]``, random sign) and the gripper's start
            point (moved ``START_MOVE_M[level]`` back or sideways, up or down): the state changes, the scene does not
language    the instruction: a paraphrase the policy never saw (``PARAPHRASES[level]``: synonyms, rephrasings,
            indirect wordings that also name the other colour); nothing else changes
light       the light: intensity scaled by ``(1 + LIGHT_GAIN[level])`` or its inverse, its direction turned by
            ``LIGHT_TURN_DEG[level]``, its colour tinted by up to ``LIGHT_TINT[level]`` per channel
texture     background and table: level 1 tints the table, level 2 paints a random pattern on it, level 3 also
            repaints the floor and walls
noise       sensor noise on every rendered frame: Gaussian blur of ``BLUR_SIGMA_PX[level]`` pixels, then Gaussian
            pixel noise of std ``NOISE_STD[level]`` (of 255), drawn anew for each frame
layout      the objects: each cube moved ``LAYOUT_MOVE_M[level]`` in a random direction (its row keeps it), and
            ``DISTRACTORS[level]`` distractor boxes of other colours on the table
==========  ===========================================================================================================

Listings (:func:`shift_episodes`) pair every shifted episode with an unshifted one of the same scene seed, so
the difference between a category and the unshifted rate is measured on the same scenes; :func:`shift_tables`
reports the unshifted rate, each category's (and level's) rate, and the pooled shifted rate.

Pure numpy: the simulator side applies the draws (``vjepa_wam.sim.demo_shift``).  Shape letters: H/W pixels.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from vjepa_wam.sim.base import EpisodeSpec
from vjepa_wam.sim.evaluate import summarize
from vjepa_wam.sim.libero_plus import CATEGORIES as _LIBERO_PLUS_CATEGORIES

CATEGORIES = tuple(_LIBERO_PLUS_CATEGORIES.values())  # camera, robot_init, language, light, texture, noise, layout
LEVELS = (1, 2, 3)
SHIFT_SUITE = "demo_shift"

# magnitudes per level (index 0 = level 1)
CAMERA_MOVE_M = (0.03, 0.06, 0.10)
CAMERA_TURN_DEG = (3.0, 6.0, 10.0)
JOINT_OFFSET_RAD = (0.04, 0.08, 0.12)
START_MOVE_M = (0.03, 0.06, 0.09)
LIGHT_GAIN = (0.3, 0.6, 1.0)
LIGHT_TURN_DEG = (15.0, 30.0, 45.0)
LIGHT_TINT = (0.1, 0.2, 0.3)
BLUR_SIGMA_PX = (0.5, 0.8, 1.2)
NOISE_STD = (4.0, 8.0, 14.0)
LAYOUT_MOVE_M = (0.015, 0.025, 0.035)
LAYOUT_MAX_X_M = 0.02  # cubes never leave their row by more than this (the two rows are 13 cm apart)
DISTRACTORS = (1, 2, 3)

PARAPHRASES = (
    ("touch the {colour} cube", "reach for the {colour} cube", "go to the {colour} cube", "reach the {colour} block"),
    (
        "move the gripper to the {colour} cube",
        "put the gripper above the {colour} block",
        "bring your hand to the {colour} box",
        "the {colour} cube: reach it",
    ),
    (
        "please move your gripper over to the cube that is {colour}",
        "find the {colour} one among the cubes and reach it",
        "your target is the {colour} cube, not the {other} one",
        "without touching anything else, reach the {colour} cube",
    ),
)


@dataclass(frozen=True)
class Shift:
    """One category at one level; ``seed`` selects the family of draws (episode seeds select within it).

    Args:
        category: one of :data:`CATEGORIES`.
        level: one of :data:`LEVELS` (1: mild ... 3: strong).
        seed: shift seed (another seed draws other perturbations of the same magnitudes).
    """

    category: str
    level: int
    seed: int = 0

    def __post_init__(self) -> None:
        if self.category not in CATEGORIES:
            raise ValueError(f"shift category {self.category!r}: expected one of {list(CATEGORIES)}")
        if self.level not in LEVELS:
            raise ValueError(f"shift level {self.level!r} ({self.category}): expected one of {list(LEVELS)}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Shift:
        unknown = set(data) - {"category", "level", "seed"}
        if unknown:
            raise ValueError(f"shift {dict(data)}: unknown keys {sorted(unknown)}; expected category, level, seed")
        if "category" not in data or "level" not in data:
            raise ValueError(f"shift {dict(data)}: needs 'category' and 'level'")
        return cls(str(data["category"]), int(data["level"]), int(data.get("seed", 0)))

    def rng(self, episode_seed: int, *stream: int) -> np.random.Generator:
        """The generator of one episode's draws (``stream`` separates independent draws, e.g. frame indices)."""
        return np.random.default_rng((self.seed, CATEGORIES.index(self.category), self.level, episode_seed, *stream))

    def magnitude(self, table: Sequence[float]) -> float:
        return float(table[self.level - 1])


# -- draws -------------------------------------------------------------------------------------------------------
def unit_vector(rng: np.random.Generator, dims: int = 3) -> np.ndarray:
    v = rng.normal(size=dims)
    return v / np.linalg.norm(v)


def rotation_matrix(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues' rotation about a unit ``axis``."""
    x, y, z = axis
    k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * k @ k


def camera_draw(shift: Shift, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(position offset (3,) in metres, rotation (3, 3) applied to the camera frame)."""
    rng = shift.rng(seed)
    offset = unit_vector(rng) * shift.magnitude(CAMERA_MOVE_M)
    return offset, rotation_matrix(unit_vector(rng), np.radians(shift.magnitude(CAMERA_TURN_DEG)))


def robot_draw(shift: Shift, seed: int, joints: int) -> tuple[np.ndarray, np.ndarray]:
    """(joint offsets (joints,) in radians, start-point offset (3,) in metres: back or sideways, up or down)."""
    rng = shift.rng(seed)
    offsets = rng.choice((-1.0, 1.0), size=joints) * shift.magnitude(JOINT_OFFSET_RAD)
    angle = rng.uniform(0.5 * np.pi, 1.5 * np.pi)  # horizontal direction with x <= 0: away from the cube rows
    move = shift.magnitude(START_MOVE_M)
    start = np.array([np.cos(angle) * move, np.sin(angle) * move, rng.choice((-0.5, 0.5)) * move])
    return offsets, start


def paraphrase(shift: Shift, seed: int, colour: str, other: str) -> str:
    templates = PARAPHRASES[shift.level - 1]
    return templates[int(shift.rng(seed).integers(len(templates)))].format(colour=colour, other=other)


def light_draw(shift: Shift, seed: int, direction: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(intensity gain, new unit direction, colour tint (3,) with mean 1) of a light pointing along ``direction``."""
    rng = shift.rng(seed)
    gain = (1 + shift.magnitude(LIGHT_GAIN)) ** rng.choice((-1.0, 1.0))
    axis = np.cross(direction, unit_vector(rng))
    turned = rotation_matrix(axis / np.linalg.norm(axis), np.radians(shift.magnitude(LIGHT_TURN_DEG))) @ direction
    tint = 1 + rng.uniform(-1, 1, size=3) * shift.magnitude(LIGHT_TINT)
    return float(gain), turned / np.linalg.norm(turned), tint / tint.mean()


def random_colour(rng: np.random.Generator) -> np.ndarray:
    """An RGB colour in [0, 1] of random hue, saturation 0.3-0.8, value 0.35-0.95."""
    import colorsys

    return np.asarray(colorsys.hsv_to_rgb(rng.uniform(), rng.uniform(0.3, 0.8), rng.uniform(0.35, 0.95)))


def pattern(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random two-colour texture (H, W, 3) uint8: checker, stripes or blotches, random period and colours."""
    a, b = random_colour(rng), random_colour(rng)
    period = rng.uniform(0.04, 0.2) * max(height, width)
    rows, cols = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    kind = int(rng.integers(3))
    if kind == 0:
        mask = ((rows // period + cols // period) % 2).astype(bool)
    elif kind == 1:
        angle = rng.uniform(0, np.pi)
        mask = ((rows * np.sin(angle) + cols * np.cos(angle)) // (period / 2) % 2).astype(bool)
    else:
        coarse = rng.uniform(size=(int(height / period) + 2, int(width / period) + 2))
        mask = coarse[(rows / period).astype(int), (cols / period).astype(int)] > 0.5
    image = np.where(mask[..., None], a, b)
    return (np.clip(image, 0, 1) * 255).astype(np.uint8)


def layout_draw(shift: Shift, seed: int, cubes: int) -> np.ndarray:
    """(cubes, 2) horizontal cube offsets in metres: length ``LAYOUT_MOVE_M[level]``, x clipped to the row."""
    rng = shift.rng(seed)
    angles = rng.uniform(0, 2 * np.pi, size=cubes)
    offsets = shift.magnitude(LAYOUT_MOVE_M) * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    offsets[:, 0] = np.clip(offsets[:, 0], -LAYOUT_MAX_X_M, LAYOUT_MAX_X_M)
    return offsets


def distractor_positions(
    shift: Shift, seed: int, avoid_xy: np.ndarray, low: Sequence[float], high: Sequence[float], clearance_m: float
) -> np.ndarray:
    """(DISTRACTORS[level], 2) positions in the box [low, high], ``clearance_m`` from ``avoid_xy`` and each other."""
    rng = shift.rng(seed, 1)
    placed = [np.asarray(p, dtype=float) for p in avoid_xy]
    count = DISTRACTORS[shift.level - 1]
    found: list[np.ndarray] = []
    for _ in range(1000):
        xy = rng.uniform(low, high)
        if all(np.linalg.norm(xy - p) >= clearance_m for p in placed):
            placed.append(xy)
            found.append(xy)
            if len(found) == count:
                return np.stack(found)
    raise RuntimeError(f"no room for {count} distractors {clearance_m} m apart in {low}..{high}")


# -- sensor noise ---------------------------------------------------------------------------------------------------
def gaussian_blur(image_HWC: np.ndarray, sigma_px: float) -> np.ndarray:
    """Separable Gaussian blur (float32 out), edges replicated; radius 3 sigma."""
    radius = max(1, int(np.ceil(3 * sigma_px)))
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_px) ** 2)
    taps /= taps.sum()
    x = np.pad(image_HWC.astype(np.float32), ((radius, radius), (radius, radius), (0, 0)), mode="edge")
    h, w = image_HWC.shape[:2]
    x = sum(t * x[i : i + h] for i, t in enumerate(taps))  # rows
    return sum(t * x[:, i : i + w] for i, t in enumerate(taps))  # columns


def sensor_noise(image_HWC: np.ndarray, shift: Shift, seed: int, frame: int, view: int) -> np.ndarray:
    """The noise category's corruption of one uint8 frame (blur, then pixel noise drawn for this frame and view)."""
    rng = shift.rng(seed, frame, view)
    blurred = gaussian_blur(image_HWC, shift.magnitude(BLUR_SIGMA_PX))
    noisy = blurred + rng.normal(0.0, shift.magnitude(NOISE_STD), size=image_HWC.shape)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


# -- listings and tables ------------------------------------------------------------------------------------------
_ID = re.compile(rf"^{SHIFT_SUITE}/(?P<category>[a-z_]+)/(?P<level>\d+)/")


def shift_episodes(
    base: Sequence[EpisodeSpec],
    categories: Sequence[str] = CATEGORIES,
    levels: Sequence[int] = LEVELS,
    shift_seed: int = 0,
) -> list[EpisodeSpec]:
    """The unshifted ``base`` episodes followed by, per category, the same scenes shifted: ``base`` is split into
    ``len(levels)`` equal blocks per task, block i at level ``levels[i]`` (ids ``demo_shift/<category>/<level>/...``).
    """
    unknown = [c for c in categories if c not in CATEGORIES]
    if unknown or not categories:
        raise ValueError(f"shift categories {list(categories)}: expected a non-empty subset of {list(CATEGORIES)}")
    for level in levels:
        Shift(categories[0], int(level))  # validates the level
    by_task: dict[str, list[EpisodeSpec]] = {}
    for episode in base:
        by_task.setdefault(episode.task, []).append(episode)
    shifted = []
    for category in categories:
        for task, episodes in by_task.items():
            if len(episodes) % len(levels):
                raise ValueError(f"{len(episodes)} episodes of task {task!r} do not split into {len(levels)} levels")
            block = len(episodes) // len(levels)
            for i, episode in enumerate(episodes):
                shift = Shift(category, int(levels[i // block]), shift_seed)
                shifted.append(
                    EpisodeSpec(
                        f"{SHIFT_SUITE}/{category}/{shift.level}/{task}/{episode.seed}",
                        SHIFT_SUITE,
                        task,
                        category=category,
                        seed=episode.seed,
                        env_kwargs={**episode.env_kwargs, "shift": shift.to_dict()},
                    )
                )
    return [*base, *shifted]


def episode_level(episode_id: str) -> int | None:
    """The shift level of a :func:`shift_episodes` id (None for an unshifted episode)."""
    match = _ID.match(episode_id)
    return int(match.group("level")) if match else None


def _rate(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    return summarize(records)["pooled"]


def shift_tables(records: Iterable[Mapping[str, Any]]) -> dict[str, Any]:
    """Unshifted rate, pooled shifted rate, and the rate of each category and of each of its levels.

    ``drop`` is the unshifted minus the pooled shifted success rate.  Empty when no record is shifted.
    """
    records = list(records)
    shifted = [r for r in records if r.get("category") in CATEGORIES]
    if not shifted:
        return {}
    unshifted = [r for r in records if not r.get("category")]
    per_category, per_level = {}, {}
    for category in CATEGORIES:
        group = [r for r in shifted if r["category"] == category]
        if group:
            per_category[category] = _rate(group)
            levels = sorted({episode_level(r["episode_id"]) for r in group} - {None})
            per_level[category] = {
                str(lv): _rate([r for r in group if episode_level(r["episode_id"]) == lv]) for lv in levels
            }
    tables = {
        "in_distribution": _rate(unshifted),
        "shifted": _rate(shifted),
        "per_category": per_category,
        "per_level": per_level,
    }
    if unshifted:
        tables["drop"] = tables["in_distribution"]["success_rate"] - tables["shifted"]["success_rate"]
    return tables


def shift_scalars(records: Iterable[Mapping[str, Any]]) -> dict[str, float]:
    """TensorBoard tag -> value of :func:`shift_tables` (``rollout/shift/...``); empty when nothing is shifted."""
    tables = shift_tables(records)
    if not tables:
        return {}
    scalars = {
        "rollout/shift/in_distribution/success": tables["in_distribution"]["success_rate"],
        "rollout/shift/pooled/success": tables["shifted"]["success_rate"],
    }
    for category, rate in tables["per_category"].items():
        scalars[f"rollout/shift/{category}/success"] = rate["success_rate"]
        for level, level_rate in tables["per_level"][category].items():
            scalars[f"rollout/shift/{category}/level_{level}/success"] = level_rate["success_rate"]
    return scalars
