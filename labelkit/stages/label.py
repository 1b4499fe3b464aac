"""``label``: K order labels per sample from VLMs (or the offline labeller) -> ``label/``.

The input is an ``annotate`` folder, or a benchmark folder: then the annotate folder
behind it (its manifest's ``inputs``) is labelled again, and images come from the
benchmark when ``generate/`` dropped them (``labelkit.images``).

One output shard per ``annotate`` shard (same index), one row per label
(``schemas.arrow.LABEL_SCHEMA``). Requests go through ``vlm_clients``: one SQLite
response cache per output folder (``cache.sqlite`` unless ``cache`` names another
file), so a rerun or a resumed build sends only what is missing. With no labeller
configured the offline labeller is used: it needs no network and marks every label
``simulated``.

A shard whose provider stopped (quota, auth, Retry-After beyond the limit) or whose
labels did not all come back fails, and is redone, from the cache, by the next run.
API keys are read from the environment by the clients and never reach this module's
outputs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from labelkit.errors import UsageError
from labelkit.stages.base import StagePlan, StageSpec, input_shards, require_input
from schemas.arrow import LABEL_SCHEMA
from schemas.io import read_table
from schemas.records import ObjectAttributes
from vlm_clients.config import LabelConfig

SCHEMA = LABEL_SCHEMA

_ROW_FIELDS = [f.name for f in LABEL_SCHEMA]


@dataclass
class LabelStageConfig(LabelConfig):
    """The ``[label]`` section: ``vlm_clients.config.LabelConfig`` plus where to cache.

    cache: SQLite response cache path; empty = ``<label folder>/cache.sqlite``. Point
    several builds at one file to share paid answers between them.
    """

    cache: str = ""


STAGE = StageSpec("label", "label", LabelStageConfig, reads={"annotated": "annotate"})


def cache_path(cfg: LabelStageConfig, out_dir: Path) -> Path:
    return Path(cfg.cache) if cfg.cache else Path(out_dir) / "cache.sqlite"


def prepare(cfg: LabelStageConfig, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    from labelkit.manifest import manifest_input, read_manifest
    from vlm_clients.engine import MissingCredentials, check_credentials

    try:  # before any request, file or cache is written
        check_credentials(cfg)
    except MissingCredentials as e:
        raise UsageError(str(e)) from None
    annotated = Path(inputs["annotated"])
    given = read_manifest(annotated) or {}
    if given.get("stage") == "aggregate":  # a benchmark: relabel the scenes behind it
        annotated = manifest_input(annotated, "annotated")
    num = input_shards(annotated, "annotate")
    scenes = str(manifest_input(annotated, "scenes"))
    return StagePlan(
        num_shards=num,
        inputs={"annotated": str(annotated.absolute()), "scenes": scenes},
        extra={"_cache": str(cache_path(cfg, out_dir).resolve())},
    )


def attributes_for_prompt(objects: list[dict]) -> list[dict]:
    """Annotated object dicts -> the prompt template's per-object fields."""
    out = []
    for o in objects:
        a = o.get("attributes")
        if a is None:
            continue  # an object without a box cannot be described (real data, unfitted)
        attrs = ObjectAttributes(**a)
        out.append(
            {
                "id": int(o["id"]),
                "is_isolated": attrs.is_isolated,
                "is_local_highest": attrs.is_local_highest,
                "size": attrs.size,
                "box_area": attrs.box_area,
                "rotation_degree": attrs.rotation_class,
                "relative_position_to_robot": attrs.relative_position_to_robot,
            }
        )
    return out


def build_requests(cfg: LabelStageConfig, plan: StagePlan, index: int) -> list:
    from labelkit.images import scene_rows
    from schemas.codec import decode_png
    from vlm_clients.labels import make_request

    annotations = read_table(require_input(plan.inputs["annotated"], index)).to_pylist()
    needs_images = any(not lab.simulated for lab in cfg.labelers)
    images = {}
    if needs_images:
        cols = ["sample_id", "rgb", "instances"]
        for row in scene_rows(plan.inputs["scenes"], index, columns=cols, batch_size=2):
            images[row["sample_id"]] = (
                decode_png(row["rgb"], f"{row['sample_id']} rgb"),
                decode_png(row["instances"], f"{row['sample_id']} instances"),
            )
    requests = []
    for ann in annotations:
        rgb, inst = images.pop(
            ann["sample_id"], (np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1), np.uint16))
        )
        requests.append(
            make_request(
                ann["sample_id"],
                rgb,
                inst,
                attributes_for_prompt(ann["objects"]),
                cfg,
                reference_order=list(ann["sph_order"]),
            )
        )
    return requests


def shard_rows(cfg: LabelStageConfig, plan: StagePlan, index: int, stats: dict):
    from vlm_clients.engine import label_requests

    requests = build_requests(cfg, plan, index)
    result = label_requests(requests, cfg, Path(plan.extra["_cache"]), progress=False)
    t = result.totals
    stats.update(
        labels=t.labels, valid=t.valid, invalid=t.invalid, failed=t.failed, sent=t.sent,
        cache_hits=t.cache_hits, input_tokens=t.input_tokens, output_tokens=t.output_tokens,
        cost_usd=round(t.cost_usd_sent, 6), no_valid_label=t.no_valid_label,
    )  # fmt: skip
    if not result.complete:
        stopped = [f"{k} stopped: {v}" for k, v in result.stopped.items()]
        why = "; ".join([*stopped, result.failure_summary()]).strip("; ")
        why = why or f"{t.failed} labels failed"
        raise RuntimeError(f"labelling incomplete ({why}); rerun to resume from the cache")
    for row in result.rows:
        d = row.to_dict()
        yield {k: d[k] for k in _ROW_FIELDS}


@dataclass
class CostEstimate:
    requests: int
    cost_usd: float
    simulated: bool

    def describe(self) -> str:
        if self.simulated:
            return "offline labeller: no network, no cost"
        return f"about ${self.cost_usd:,.0f} before re-asks and retries"


def estimate_cost(
    cfg: LabelStageConfig, samples: int, tokens_in: int = 2500, tokens_out: int | None = None
) -> CostEstimate:
    """Requests and cost for ``samples`` samples from the price table (no cache lookup).

    tokens_in / tokens_out: per-request estimates (a 1408 x 1024 image plus the prompt
    text for ~40 objects; None: the answer for 40 objects in ``cfg.prompt``'s reasoning
    mode, ``expected_output_tokens``; ``labelkit label --plan`` counts the real prompts)."""
    from vlm_clients.prompt_text import expected_output_tokens

    if tokens_out is None:
        tokens_out = expected_output_tokens(cfg.prompt, 40)
    requests, cost = 0, 0.0
    for lab in cfg.labelers:
        n = samples * lab.samples
        requests += n
        cost += (
            n
            * (tokens_in * lab.price_input_per_mtok + tokens_out * lab.price_output_per_mtok)
            / 1e6
        )
    return CostEstimate(requests, cost, all(lab.simulated for lab in cfg.labelers))


def print_plan(cfg: LabelStageConfig, annotated: Path, out_dir: Path) -> None:
    """``labelkit label --plan``: requests, tokens, cost and cache hits; sends nothing."""
    from vlm_clients.engine import plan as plan_requests

    stage_plan = prepare(cfg, out_dir, {"annotated": annotated})
    total = None
    for i in range(stage_plan.num_shards):
        summary = plan_requests(
            build_requests(cfg, stage_plan, i), cfg, Path(stage_plan.extra["_cache"])
        )
        total = summary if total is None else _add(total, summary)
    if total is None:
        print("nothing to label")
        return
    print(
        f"label plan: {total.labels} labels, {total.cached} cached, {total.to_send} to send, "
        f"~{total.est_input_tokens} input + {total.est_output_tokens} output tokens, "
        f"~${total.est_cost_usd:.2f}"
    )


def _add(a, b):
    from vlm_clients.labels import PlanSummary

    return PlanSummary(
        labels=a.labels + b.labels,
        cached=a.cached + b.cached,
        to_send=a.to_send + b.to_send,
        est_input_tokens=a.est_input_tokens + b.est_input_tokens,
        est_output_tokens=a.est_output_tokens + b.est_output_tokens,
        est_cost_usd=a.est_cost_usd + b.est_cost_usd,
    )
