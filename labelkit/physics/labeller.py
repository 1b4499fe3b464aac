"""The physics labeller inside the label stage: one grounded ranking per simulated sample.

For one annotate shard (``physics_rows``): the samples are grouped by scene; each scene
is rebuilt from its seed with ``generators.sim.generate.rollout_states`` (the generator's
own physics, without rendering), stepping its rollout to each stored step. The rebuilt
poses are checked against the stored boxes (``POSE_TOLERANCE``) before anything is
tried, so a label can never describe a different scene than the one in the benchmark.
Each state is then ranked by ``labelkit.physics.rank.rank_state`` and written as one
label row: ``labeler`` the labeller's name, ``model`` ``MODEL``, the ranking, and the
outcomes JSON in ``raw_text`` (``PhysicsRanking.to_json``).

Rows hold no wall-clock value (``latency_s`` is 0), so a rerun writes the same bytes;
the stage's shard stats carry trials, physics steps and seconds.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from generators.bullet import BulletClient
from generators.sim.config import SimConfig
from generators.sim.generate import rollout_states
from generators.sim.object_sets import scene_object_set
from labelkit.config import from_dict
from labelkit.errors import UsageError
from labelkit.physics.config import PhysicsConfig
from labelkit.physics.rank import FORMAT, rank_state, sample_rng
from labelkit.physics.trial import PoseState, snapshot
from labelkit.picking.config import RolloutPickConfig
from priors import PriorsConfig, sph_order

MODEL = "physics-sim"
"""``model`` of the physics label rows."""

POSE_TOLERANCE = 1e-6
"""Largest difference (m, and quaternion components) allowed between a rebuilt state and
the stored sample's boxes."""


class ReplayMismatch(RuntimeError):
    """A rebuilt scene does not match the stored sample (another simulator build?)."""


def plan_extra(cfg, scenes: Path, annotated: Path) -> dict:
    """The label stage's plan entries: the generator settings scenes are rebuilt with (its
    ``[sim]`` and ``[pick]``) and the priors of the SPH order (from the generate and
    annotate manifests). Real frames
    are refused (``UsageError``), before anything is written."""
    from labelkit.manifest import read_manifest

    gen = (read_manifest(scenes) or {}).get("config") or {}
    source = gen.get("source", "sim")
    if source != "sim":
        name = next(lab.name for lab in cfg.labelers if lab.physical)
        raise UsageError(
            f"[label] labeller {name!r}: the physics labeller tries picks in simulation and "
            f"works on simulated scenes only; {scenes} holds {source} frames "
            "(remove the physics labeller for real data)"
        )
    ann = (read_manifest(annotated) or {}).get("config") or {}
    sim = from_dict(SimConfig, gen.get("sim") or {}, where=f"{scenes}/manifest.json [sim]")
    pick = from_dict(
        RolloutPickConfig, gen.get("pick") or {}, where=f"{scenes}/manifest.json [pick]"
    )
    priors = from_dict(
        PriorsConfig, ann.get("priors") or {}, where=f"{annotated}/manifest.json [priors]"
    )
    return {"_sim": sim, "_pick": pick, "_priors": priors}


def label_rows(labeler, cfg, plan, annotations: Sequence[dict], earlier: Sequence[dict], stats):
    """The label stage's hook: this labeller's rows for one shard; ``earlier``: the rows
    of the labellers that ran before (their valid rankings' first picks are audited)."""
    others: dict[str, list[list[int]]] = {}
    for row in earlier:
        if row["valid"]:
            others.setdefault(row["sample_id"], []).append(list(row["ranking"]))
    yield from physics_rows(
        labeler.name, cfg.physics, plan.extra["_sim"], plan.extra["_priors"], annotations,
        others, stats, plan.extra.get("_pick"),
    )  # fmt: skip


def physics_rows(
    name: str,
    cfg: PhysicsConfig,
    scene: SimConfig,
    priors: PriorsConfig,
    annotations: Sequence[dict],
    others: dict[str, list[list[int]]],
    stats: dict,
    pick: RolloutPickConfig | None = None,
) -> Iterator[dict]:
    """Label rows (``LABEL_SCHEMA`` dicts) of the physics labeller for one shard.

    annotations: the annotate rows of the shard (sim samples). others: sample id -> the
    other labellers' rankings (their first ``cfg.audit_k`` picks are tried too).
    stats: gets ``physics_trials``, ``physics_steps``, ``physics_samples`` and
    ``physics_cpu_s`` added. pick: the generator's ``[generate.pick]`` (defaults when
    None), for scenes whose rollout picks.
    """
    specs = scene_object_set(scene)
    by_scene: dict[tuple, list[dict]] = defaultdict(list)
    for ann in annotations:
        by_scene[(ann["scene_id"], ann["difficulty"], int(ann["seed"]))].append(ann)
    for (_, difficulty, seed), rows in by_scene.items():
        wanted = {int(a["step"]): a for a in rows}
        for step, state in replay(scene, difficulty, seed, sorted(wanted), specs, pick):
            ann = wanted[step]
            check_replay(state, ann)
            t0 = time.process_time()
            ee_pose = np.asarray(ann["ee_pose"], dtype=np.float64)
            extra = [i for r in others.get(ann["sample_id"], []) for i in r[: cfg.audit_k]]
            result = rank_state(
                state,
                lambda s, e=ee_pose: [int(i) for i in sph_order(s.arrays(), e, priors)],
                ee_pose[:3],
                cfg,
                scene,
                sample_rng(cfg, ann["sample_id"]),
                extra=extra,
                first_sph=[int(i) for i in ann["sph_order"]],
            )
            stats["physics_samples"] = stats.get("physics_samples", 0) + 1
            stats["physics_trials"] = stats.get("physics_trials", 0) + len(result.tried)
            stats["physics_steps"] = stats.get("physics_steps", 0) + result.steps
            stats["physics_cpu_s"] = round(
                stats.get("physics_cpu_s", 0.0) + time.process_time() - t0, 3
            )
            yield label_row(ann["sample_id"], name, result.ranking, result.to_json(cfg))


def replay(
    scene: SimConfig,
    difficulty: str,
    seed: int,
    steps: Sequence[int],
    specs=None,
    pick: RolloutPickConfig | None = None,
) -> Iterator[tuple[int, PoseState]]:
    """(step, snapshot) of the generator's rollout of one scene, for each of ``steps``
    (``pick``: its ``[generate.pick]``, defaults when None)."""
    wanted = set(steps)
    if not wanted:
        return
    last = max(wanted)
    from labelkit.picking.rollout import picker_for

    with BulletClient(renderer="tiny") as client:
        picker = picker_for(scene, pick)
        for step, live in rollout_states(
            client, scene, difficulty, seed, specs=specs, picker=picker
        ):
            if step in wanted:
                yield step, snapshot(live)
            if step >= last:
                break


def check_replay(state: PoseState, ann: dict) -> None:
    """Raise ``ReplayMismatch`` unless ``state`` holds the stored sample's objects at its
    stored box poses (within ``POSE_TOLERANCE``)."""
    stored = {int(o["id"]): o for o in ann["objects"]}
    if sorted(stored) != sorted(state.ids):
        raise ReplayMismatch(
            f"{ann['sample_id']}: the rebuilt scene holds objects {sorted(state.ids)}, the "
            f"sample {sorted(stored)}; was it generated with another [generate] config?"
        )
    worst = 0.0
    for b in state.bodies:
        o = stored[b.object_id]
        worst = max(
            worst,
            float(np.max(np.abs(b.center - np.asarray(o["center_world"])))),
            float(np.max(np.abs(b.quat - np.asarray(o["quat_world"])))),
        )
    if worst > POSE_TOLERANCE:
        raise ReplayMismatch(
            f"{ann['sample_id']}: the rebuilt scene differs from the stored poses by {worst:.2e} "
            f"(> {POSE_TOLERANCE:g}); the generate stage ran with another PyBullet build or CPU"
        )


def label_row(sample_id: str, name: str, ranking: list[int], raw_text: str) -> dict:
    """One ``LABEL_SCHEMA`` row of the physics labeller."""
    return {
        "sample_id": sample_id,
        "labeler": name,
        "model": MODEL,
        "prompt_version": FORMAT,
        "sample_index": 0,
        "ranking": [int(i) for i in ranking],
        "valid": True,
        "error": "",
        "simulated": False,
        "raw_text": raw_text,
        "latency_s": 0.0,
        "input_tokens": 0,
        "output_tokens": 0,
        "cost_usd": 0.0,
    }
