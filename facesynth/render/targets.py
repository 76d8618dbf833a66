"""Which views an item gets: the target poses (``render.targets``: the paper's ``near_view``
choice from the input's |yaw|, or a fixed list of baked poses), their names, and the generic
shapes each view is rendered with (``render.shapes``: all, or a deterministic random draw)."""

from __future__ import annotations

import hashlib

from ..errors import ConfigError
from ..tables import table_name

# |input yaw| -> target yaws, first rule with |yaw| < max_yaw wins (the paper's code's choice).
DEFAULT_NEAR_VIEW = (
    {"max_yaw": 15.0, "yaws": "all"},
    {"max_yaw": 40.0, "yaws": [40.0, 55.0, 75.0]},
    {"max_yaw": 181.0, "yaws": [55.0, 75.0]},
)


def near_view_targets(abs_yaw: float, available: list[float],
                      rules=DEFAULT_NEAR_VIEW) -> list[float]:
    """Target yaws for an input of |yaw| `abs_yaw` (degrees): the first rule with
    ``abs_yaw < max_yaw``; ``yaws: all`` means every available yaw. Yaws that were not baked
    are left out."""
    avail = sorted(set(float(a) for a in available), key=abs)
    for rule in rules:
        if abs_yaw < float(rule["max_yaw"]):
            want = avail if rule["yaws"] == "all" else [float(y) for y in rule["yaws"]]
            return [y for y in avail if any(abs(y - x) < 0.5 for x in want)]
    return []


PITCH_CHOICES = ("nearest", "level", "all")  # render.pitch


def choose_pitch(poses: list[tuple], pitch: float, rule: str = "nearest") -> list[tuple]:
    """Of `poses` (baked (yaw, pitch, roll) keys), per (yaw, roll) the one whose pitch is nearest
    the photo's `pitch` (degrees; ``nearest``: the head turns and keeps its tilt) or nearest 0
    (``level``: the tilt levelled, as the paper's tables are baked); ``all``: every one. Ties go
    to the smaller |pitch|. The order of `poses` is kept."""
    if rule == "all":
        return list(poses)
    want = 0.0 if rule == "level" else float(pitch)
    best: dict[tuple, tuple] = {}
    for p in poses:
        k = (p[0], p[2])
        if k not in best or (abs(p[1] - want), abs(p[1])) < (abs(best[k][1] - want), abs(best[k][1])):
            best[k] = p
    return [p for p in poses if best[(p[0], p[2])] == p]


def pose_key(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> tuple[float, float, float]:
    """(yaw, pitch, roll) rounded to 0.1 deg: the key of a baked pose."""
    return (round(float(yaw), 1), round(float(pitch), 1), round(float(roll), 1))


def pose_name(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> str:
    """``yaw40``, ``yaw40_pitchm10``, ... (the table name without the shape)."""
    name = table_name(0, yaw, pitch, roll).split("_", 1)[1]
    return name.replace("_pitch00", "") if not pitch else name


def parse_targets(targets, available: list[tuple[float, float, float]]) -> list[tuple[tuple, bool]] | None:
    """Fixed target poses -> [(baked pose key, exact)] (None for near_view): a [yaw, pitch, roll]
    is that pose (exact); a bare yaw is every baked pose of that yaw with roll 0 (`choose_pitch`
    picks among them per photo). Raises ConfigError when a pose was not baked."""
    if targets == "near_view":
        return None
    out = []
    for t in targets:
        bare = isinstance(t, (int, float))
        p = [float(t)] if bare else [float(a) for a in t]
        key = pose_key(*(p + [0.0] * (3 - len(p))))
        if bare:
            match = [a for a in available if abs(a[0] - key[0]) < 0.51 and abs(a[2]) < 0.51]
        else:
            match = [a for a in available if all(abs(x - y) < 0.51 for x, y in zip(a, key))][:1]
        if not match:
            have = ", ".join(f"[{a[0]:g}, {a[1]:g}, {a[2]:g}]" for a in sorted(available))
            raise ConfigError(f"render.targets: pose {list(key)} is not among the baked tables ({have})")
        out += [(a, not bare) for a in match]
    return out


def choose_shapes(key: str, view: str, shapes: list[int], spec, seed: int) -> list[int]:
    """Shape indices to render `view` of item `key` with: all, or the k shapes with the
    smallest hash of (seed, key, view, shape) — a uniform draw without replacement that is the
    same on every machine and run (and costs microseconds)."""
    if spec == "all":
        return list(shapes)
    k = min(int(spec["random"]), len(shapes))
    base = f"{seed}\0{key}\0{view}\0".encode("utf-8", "surrogateescape")
    ranked = sorted(shapes, key=lambda sh: hashlib.blake2b(base + str(sh).encode(), digest_size=8).digest())
    return sorted(int(x) for x in ranked[:k])
