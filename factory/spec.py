"""The build spec: what a dataset is, validated on construction and stored in its attributes.

    spec = BuildSpec(robot="sawyer", samples=100_000)
    spec.steps, spec.to_attrs()
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

__all__ = ["BuildSpec", "StoreRobot", "SEMANTICS", "GEOMETRIES", "GENERATOR", "default_chunk_size"]

SEMANTICS = ("overlap", "center")
GEOMETRIES = ("visual", "collision")
# Revision of how a sample is computed, bumped whenever the same spec would give other voxels:
# 1 = float32 forward kinematics on the generating device; 2 = float64 FK rounded to float32;
# 3 = an open mesh's inside counts up to its box's sides (overlap then contains center).
# A store records its revision; resuming or recomputing it with another one is refused.
GENERATOR = 3


def _parse_int(name: str, value, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        try:
            if isinstance(value, float) and not value.is_integer():
                raise ValueError
            value = int(value)
        except (TypeError, ValueError):
            raise ValueError(f"Expected an integer for {name}. Got {value!r}") from None
    if value < lo or (hi is not None and value > hi):
        rng = f">= {lo}" if hi is None else f"from [{lo}, {hi}]"
        raise ValueError(f"Expected {name} {rng}. Got {value}")
    return value


def _parse_choice(name: str, value, choices) -> str:
    if value not in choices:
        raise ValueError(f"Expected {name} in {', '.join(choices)}. Got {value!r}")
    return value


def default_chunk_size(shard_size: int) -> int:
    """The largest divisor of ``shard_size`` up to 100 (a chunk must divide its shard)."""
    if shard_size < 1:
        return 1  # BuildSpec rejects the shard size with its own message
    return max(c for c in range(1, min(100, shard_size) + 1) if shard_size % c == 0)


@dataclass(frozen=True)
class BuildSpec:
    """Everything that determines a dataset's content. Two builds with equal specs give equal
    data; resuming needs an equal spec.

    ``dt``/``steps``: the time discretisation (``None``: the robot's Table II dt);
    ``certified``: dilate each step by half the motion bound so the continuous sweep is
    contained; ``urdf``: a user robot ``{path, base, tip, shape, voxel, origin}``;
    ``generator``: the revision of the sample computation (:data:`GENERATOR`); ``eval_first``:
    the evaluation split is the first ``eval_fraction`` of samples instead of the last, so
    stores of any size with the same eval count share their eval rows and the first rows of
    their train split (what ``factory study data`` builds)."""

    robot: str
    samples: int
    seed: int = 0
    shard_size: int = 1000
    chunk_size: int = 100          # samples per Zarr chunk (the training read unit)
    dt: float | None = None
    steps: int | None = None
    certified: bool = False
    semantics: str = "overlap"
    geometry: str = "visual"
    eval_fraction: float = 0.1     # the paper's 90k/10k split
    eval_first: bool = False       # the eval split is the first samples, not the last
    urdf: dict | None = field(default=None)
    generator: int = GENERATOR

    def __post_init__(self):
        object.__setattr__(self, "samples", _parse_int("--samples", self.samples, 1))
        object.__setattr__(self, "seed", _parse_int("--seed", self.seed, 0, 2**63 - 1))
        object.__setattr__(self, "shard_size", _parse_int("--shard-size", self.shard_size, 1,
                                                          10_000_000))
        chunk = min(_parse_int("chunk size", self.chunk_size, 1), self.shard_size)
        if self.shard_size % chunk:
            raise ValueError(f"Expected a shard size that is a multiple of the chunk size "
                             f"{chunk}. Got {self.shard_size}")
        object.__setattr__(self, "chunk_size", chunk)
        _parse_choice("--semantics", self.semantics, SEMANTICS)
        _parse_choice("--geometry", self.geometry, GEOMETRIES)
        if self.dt is not None and self.steps is not None:
            raise ValueError("Expected at most one of --dt and --steps. Got both")
        if self.dt is not None and not (0 < float(self.dt) <= 1 and math.isfinite(self.dt)):
            raise ValueError(f"Expected --dt in (0, 1]. Got {self.dt}")
        if self.steps is not None:
            object.__setattr__(self, "steps", _parse_int("--steps", self.steps, 2))
        if not 0.0 <= float(self.eval_fraction) < 1.0:
            raise ValueError(f"Expected --eval-fraction in [0, 1). Got {self.eval_fraction}")
        if not isinstance(self.eval_first, bool):
            raise ValueError(f"Expected eval_first True or False. Got {self.eval_first!r}")

    @property
    def num_shards(self) -> int:
        return -(-self.samples // self.shard_size)

    def shard_range(self, k: int) -> tuple[int, int]:
        start = k * self.shard_size
        return start, min(self.samples, start + self.shard_size)

    def shard_of(self, index: int) -> int:
        return index // self.shard_size

    @property
    def num_eval(self) -> int:
        return int(round(self.samples * self.eval_fraction))

    def split_ranges(self) -> tuple[range, range]:
        """(train, eval) sample ranges: the eval split is the last ``num_eval`` samples, or the
        first with ``eval_first``."""
        n, e = self.samples, self.num_eval
        return (range(e, n), range(0, e)) if self.eval_first else (range(0, n - e), range(n - e, n))

    def resolve_steps(self, robot_dt: float) -> int:
        if self.steps is not None:
            return self.steps
        return int(round(1.0 / (self.dt if self.dt is not None else robot_dt))) + 1

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> BuildSpec:
        return cls(**{"generator": 1, **d})  # stores from before the field are revision 1

    def content_key(self) -> dict:
        """The fields that decide content (shard layout excluded: it changes no sample)."""
        d = self.to_dict()
        for k in ("shard_size", "chunk_size"):
            d.pop(k)
        return d


@dataclass(frozen=True)
class StoreRobot:
    """The store's ``robot`` attribute as a value: the robot and grid its samples are of.

    Written once by the build (:meth:`to_attrs`, keys in this order), read by every consumer
    through :meth:`from_attrs` (``Dataset.robot``) instead of string keys."""

    name: str
    dof: int
    joint_names: tuple[str, ...]
    joint_types: tuple[str, ...]
    lower: tuple[float, ...]          # joint limits (rad, m)
    upper: tuple[float, ...]
    links: tuple[str, ...]
    geometry: str
    kind: str
    shape: tuple[int, int, int]       # the grid: voxels (X, Y, Z) of width voxel (m), lower
    voxel: float                      # corner at origin (m)
    origin: tuple[float, float, float]
    dt: float | None
    steps: int
    levers: tuple[float, ...]
    source: dict = field(default_factory=dict)
    space_usage_paper: float | None = None

    def __post_init__(self):
        if self.dof < 1 or len(self.lower) != self.dof or len(self.upper) != self.dof:
            raise ValueError(f"Expected dof >= 1 and {self.dof} joint limits each. Got "
                             f"{len(self.lower)} and {len(self.upper)}")
        if len(self.shape) != 3 or min(self.shape) < 1:
            raise ValueError(f"Expected a grid shape of 3 positive sizes. Got {self.shape}")

    @property
    def voxels(self) -> int:
        return math.prod(self.shape)

    @property
    def grid(self) -> dict:
        return {"shape": list(self.shape), "voxel": self.voxel, "origin": list(self.origin)}

    def to_attrs(self) -> dict:
        d = {k: getattr(self, k) for k in ("name", "dof")}
        d.update({k: list(getattr(self, k)) for k in ("joint_names", "joint_types", "lower", "upper", "links")})
        d.update(geometry=self.geometry, kind=self.kind, grid=self.grid, dt=self.dt, steps=self.steps,
                 levers=list(self.levers), source=dict(self.source), space_usage_paper=self.space_usage_paper)
        return d

    @classmethod
    def from_attrs(cls, d: dict) -> StoreRobot:
        g = d["grid"]
        return cls(name=d["name"], dof=int(d["dof"]), joint_names=tuple(d["joint_names"]),
                   joint_types=tuple(d["joint_types"]), lower=tuple(d["lower"]), upper=tuple(d["upper"]),
                   links=tuple(d["links"]), geometry=d["geometry"], kind=d["kind"],
                   shape=tuple(int(s) for s in g["shape"]), voxel=float(g["voxel"]),
                   origin=tuple(float(o) for o in g["origin"]), dt=d.get("dt"), steps=int(d["steps"]),
                   levers=tuple(d.get("levers", ())), source=dict(d.get("source") or {}),
                   space_usage_paper=d.get("space_usage_paper"))
