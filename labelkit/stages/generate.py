"""``generate``: simulated clutter scenes (or imported real frames) -> ``scenes/`` shards.

Counts are given in samples per difficulty. A difficulty with ``n`` samples has
``ceil(n / sim.states_per_scene)`` scenes; every scene yields ``states_per_scene``
rollout states except the last, which yields the remainder, so the totals are exact
(the paper's 163,222). Shards never mix difficulties: for each difficulty in
``easy, moderate, hard`` order, its scenes are cut into runs of ``scenes_per_shard``
consecutive scene indices. A
shard is a pure function of (config, shard index): each scene's seed derives from
the base seed, the difficulty and the scene index (``scene_seed``), so shard 7 of a
Slurm array renders the same bytes as shard 7 of a workstation run.

Real frames (``source = "real"``): every frame folder found under ``real_dir`` becomes
one sample; shards hold ``frames_per_shard`` frames in sorted order.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import math
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from generators.real.config import RealConfig
from generators.sim.config import SimConfig
from labelkit.config import HASH_CHANGES, HASH_WHEN, from_dict
from labelkit.picking.config import RolloutPickConfig
from labelkit.stages.base import StagePlan, StageSpec
from schemas.arrow import SAMPLE_SCHEMA
from schemas.codec import PNG_LEVEL, encode_sample
from schemas.records import DIFFICULTIES

SCHEMA = SAMPLE_SCHEMA

MAX_SAMPLES = 10_000_000
"""Most samples per difficulty one build accepts (60x the paper's 54,408): above it the
per-shard lists of the plan and the manifests stop being small."""


@dataclass
class GenerateConfig:
    """The ``[generate]`` section.

    seed: base seed of every scene. samples: number of samples per difficulty.
    scenes_per_shard: scenes in one shard (each gives ``sim.states_per_scene`` samples).
    source: ``sim`` renders PyBullet scenes; ``real`` imports frames from ``real_dir``.
    png_level: zlib level of the stored PNGs (0-9).
    """

    seed: int = 0
    samples: dict[str, int] = field(default_factory=lambda: {"easy": 4})
    scenes_per_shard: int = 1
    source: Literal["sim", "real"] = "sim"
    real_dir: str = ""
    frames_per_shard: int = 16
    png_level: int = PNG_LEVEL
    sim: SimConfig = field(default_factory=SimConfig)
    real: RealConfig = field(default_factory=RealConfig, metadata=HASH_CHANGES)
    """The ``[generate.real]`` table, typed: ``generators.real.config.RealConfig`` (an
    unknown key is refused when the config is loaded, naming the file and the key). It
    enters the config hash as the keys set (``HASH_CHANGES``), so folders made with the
    untyped table keep their hashes."""
    pick: RolloutPickConfig = field(
        default_factory=RolloutPickConfig, metadata={HASH_WHEN: lambda cfg: _picks(cfg)}
    )
    """The ``[generate.pick]`` table: the suction pick and settle of the pick rollout
    (``sim.rollout_mode = "pick"``; ``labelkit.picking.config.RolloutPickConfig``, the
    keys of ``[eval.pick]`` and ``settle``). Under ``rollout_mode = "pick"`` it enters the
    config hash with every value, defaults included (``HASH_WHEN``), so a changed pick
    default changes the lineage and the next build regenerates; under ``teleport`` it is
    unused and left out, so those builds keep their hashes."""

    def __post_init__(self) -> None:
        if isinstance(self.real, dict):
            self.real = from_dict(RealConfig, self.real, where="[generate.real]", prefix="real.")
        if isinstance(self.pick, dict):
            self.pick = from_dict(
                RolloutPickConfig, self.pick, where="[generate.pick]", prefix="pick."
            )
        for name, n in self.samples.items():
            if name not in DIFFICULTIES:
                raise ValueError(f"samples.{name}: unknown difficulty; use one of {DIFFICULTIES}")
            if isinstance(n, bool) or not isinstance(n, int) or n < 0:
                raise ValueError(f"samples.{name}: must be a count >= 0, got {n!r}")
            if n > MAX_SAMPLES:
                raise ValueError(
                    f"samples.{name}: {n} is more than the {MAX_SAMPLES:,} samples per "
                    "difficulty labelkit plans for; split the build into several configs"
                )
        if self.source != "real" and not any(self.samples.values()):
            raise ValueError(
                f"samples: {self.samples or '{}'} asks for no scene at all; give at least one "
                "difficulty a count >= 1"
            )
        if self.scenes_per_shard < 1:
            raise ValueError(f"scenes_per_shard: must be >= 1, got {self.scenes_per_shard}")
        if self.frames_per_shard < 1:
            raise ValueError(f"frames_per_shard: must be >= 1, got {self.frames_per_shard}")
        if not 0 <= self.png_level <= 9:
            raise ValueError(f"png_level: must be in 0..9, got {self.png_level}")
        if self.source == "real" and not self.real_dir:
            raise ValueError("real_dir: source = 'real' needs a folder of frames (--from-real DIR)")

    def num_scenes(self, difficulty: str) -> int:
        return math.ceil(self.samples.get(difficulty, 0) / self.sim.states_per_scene)

    def states_of(self, difficulty: str, scene_index: int) -> int:
        """Rollout states rendered for one scene (the last scene takes the remainder)."""
        left = self.samples.get(difficulty, 0) - scene_index * self.sim.states_per_scene
        return max(0, min(self.sim.states_per_scene, left))

    def num_shards(self) -> int:
        """Shards of the whole build, O(1): per difficulty, ceil(scenes / scenes_per_shard)."""
        return sum(-(-self.num_scenes(d) // self.scenes_per_shard) for d in DIFFICULTIES)

    def shard_range(self, index: int) -> tuple[str, int, int]:
        """(difficulty, first scene index, end scene index) of shard ``index``, in O(1)."""
        first = index
        for difficulty in DIFFICULTIES:
            n = self.num_scenes(difficulty)
            count = -(-n // self.scenes_per_shard)
            if first < count:
                start = first * self.scenes_per_shard
                return difficulty, start, min(n, start + self.scenes_per_shard)
            first -= count
        raise IndexError(f"shard {index} is out of range: this build has {self.num_shards()}")

    def shard_samples(self, index: int) -> int:
        """Samples of shard ``index`` in O(1) (the last scene of a difficulty may be short)."""
        difficulty, start, end = self.shard_range(index)
        per = self.sim.states_per_scene
        return min(self.samples.get(difficulty, 0), end * per) - start * per

    def num_samples(self) -> int:
        return sum(self.samples.values())


def _picks(cfg: GenerateConfig) -> bool:
    """Whether the build's rollout picks (``[generate.pick]`` is used and hashed)."""
    return cfg.source == "sim" and cfg.sim.rollout_mode == "pick"


SET_EXAMPLE = "samples.easy=8"
"""The ``--set`` example of ``labelkit generate --help`` (a test runs it)."""

STAGE = StageSpec(
    "generate",
    "generate",
    GenerateConfig,
    sharding="source",
    help="render simulated clutter scenes (or import real frames)",
)


def add_arguments(parser) -> None:
    """``labelkit generate``'s own flag: ``--from-real DIR``."""
    parser.add_argument("--from-real", type=Path, help="import real RGB-D frames from this folder")


def apply_arguments(cfg: GenerateConfig, args) -> GenerateConfig:
    """``--from-real DIR`` sets ``source = "real"`` and ``real_dir`` (any path, as given)."""
    if getattr(args, "from_real", None) is None:
        return cfg
    return dataclasses.replace(cfg, source="real", real_dir=str(args.from_real))


def prepare(cfg: GenerateConfig, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    if cfg.source == "real":
        return _prepare_real(cfg)
    n = cfg.num_shards()
    renderer = _recorded_renderer(out_dir, n) or probe_renderer(cfg.sim.renderer)
    return StagePlan(
        num_shards=n,
        rows_per_shard=[cfg.shard_samples(i) for i in range(n)],
        extra={"renderer": renderer, "source": "sim"},
    )


def _recorded_renderer(out_dir: Path, num_shards: int) -> str | None:
    """The renderer of a complete generate folder (no shard left to render: no probe)."""
    from labelkit.manifest import done_shards, read_manifest

    data = read_manifest(out_dir) if Path(out_dir).is_dir() else None
    if not data or not data.get("renderer") or len(done_shards(out_dir)) < num_shards:
        return None
    return str(data["renderer"])


def probe_renderer(requested: str) -> str:
    """The renderer a worker will get (``egl`` or ``tiny``), found in a child process.

    The probe must not load the EGL plugin in this process: worker processes forked
    from a parent that once held an EGL context hang on their first render.
    """
    code = (
        "import sys\n"
        "from generators.bullet import BulletClient\n"
        f"c = BulletClient({requested!r})\n"
        "sys.stderr.write('RENDERER=' + c.renderer)\n"
        "c.close()\n"
    )
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, [_ROOT, os.environ.get("PYTHONPATH")])),
    }
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    for line in done.stderr.splitlines():
        if line.startswith("RENDERER="):
            return line.removeprefix("RENDERER=")
    raise RuntimeError(f"renderer {requested!r} is not available: {done.stderr.strip()[-500:]}")


_ROOT = str(Path(__file__).resolve().parents[2])


def shard_rows(cfg: GenerateConfig, plan: StagePlan, index: int, stats: dict):
    if cfg.source == "real":
        yield from _real_rows(cfg, plan, index, stats)
        return
    from generators.sim.generate import GenerationStats, generate_scene_samples, scene_seed
    from generators.sim.object_sets import scene_object_set
    from labelkit.picking.rollout import picker_for

    difficulty, start, end = cfg.shard_range(index)
    gen_stats = GenerationStats()
    picker = picker_for(cfg.sim, cfg.pick)
    specs = scene_object_set(cfg.sim)  # once per shard
    for scene_index in range(start, end):
        seed = scene_seed(cfg.seed, difficulty, scene_index)
        states = generate_scene_samples(
            cfg.sim, difficulty, scene_index, seed, gen_stats, specs, picker
        )
        with contextlib.closing(states):  # closes the scene's pybullet client at once
            yield from _encode_states(cfg, plan, gen_stats, states, difficulty, scene_index)
    stats.update(
        scenes=gen_stats.scenes,
        samples=gen_stats.samples,
        objects=gen_stats.objects,
        fallen=gen_stats.fallen,
        settle_timeouts=gen_stats.settle_timeouts,
        **_pick_stats(gen_stats.picks),
        **{f"{k}_cpu_s": round(v.cpu_s, 3) for k, v in sorted(gen_stats.phases.items())},
    )


def _pick_stats(picks) -> dict:
    """Counts of the ``pick`` rollout steps for the shard's manifest entry (none for
    ``teleport`` rollouts): picks, failed picks, summed disturbance of the others (cm)."""
    if not picks:
        return {}
    return {
        "rollout_picks": len(picks),
        "rollout_failed_picks": sum(1 for p in picks if not p.success),
        "rollout_disturbance_cm": round(sum(p.disturbance_cm for p in picks), 3),
    }


def _encode_states(cfg, plan, gen_stats, states, difficulty: str, scene_index: int):
    for sample in itertools.islice(states, cfg.states_of(difficulty, scene_index)):
        if gen_stats.renderer and gen_stats.renderer != plan.extra["renderer"]:
            raise RuntimeError(
                f"this worker renders with {gen_stats.renderer!r} but the output was started "
                f"with {plan.extra['renderer']!r}; renderers must not be mixed in one benchmark"
            )
        with gen_stats.timed("encode"):
            row = encode_sample(sample, png_level=cfg.png_level)
        yield row


def _prepare_real(cfg: GenerateConfig) -> StagePlan:
    from generators.real.frames import list_frames

    frames = list_frames(Path(cfg.real_dir), cfg.real)
    if not frames:
        raise FileNotFoundError(f"{cfg.real_dir}: no RGB-D frames found")
    n = math.ceil(len(frames) / cfg.frames_per_shard)
    return StagePlan(
        num_shards=n,
        inputs={"real": str(Path(cfg.real_dir).resolve())},
        extra={"renderer": "real", "source": "real"},
    )


def _real_rows(cfg: GenerateConfig, plan: StagePlan, index: int, stats: dict):
    from generators.real.frames import ImportStats, import_shard

    real_cfg = cfg.real
    real_stats = ImportStats()
    start = index * cfg.frames_per_shard
    frames = import_shard(Path(cfg.real_dir), real_cfg, start, cfg.frames_per_shard, real_stats)
    for sample in frames:
        yield encode_sample(sample, png_level=cfg.png_level)
    stats.update(real_stats.to_dict())
