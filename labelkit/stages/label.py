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

Labellers that need no network and run inside this stage (the physics labeller,
``labelkit.physics``) are registered in ``LOCAL_LABELERS``, one line each; they run
after the others, so they can see their rankings.

A shard whose provider stopped (quota, auth, Retry-After beyond the limit) or whose
labels did not all come back fails, and is redone, from the cache, by the next run.
API keys are read from the environment by the clients and never reach this module's
outputs.
"""

from __future__ import annotations

import dataclasses
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from labelkit.config import HASH_IF_SET
from labelkit.errors import UsageError
from labelkit.physics.config import PhysicsConfig
from labelkit.stages.base import StagePlan, StageSpec, input_shards, require_input
from priors.scene import prompt_row
from schemas.arrow import LABEL_SCHEMA
from schemas.codec import decode_png
from schemas.io import read_table
from schemas.records import ObjectAttributes, ObjectRecord
from vlm_clients.config import LabelConfig

SCHEMA = LABEL_SCHEMA

_ROW_FIELDS = [f.name for f in LABEL_SCHEMA]


@dataclass
class LabelStageConfig(LabelConfig):
    """The ``[label]`` section: ``vlm_clients.config.LabelConfig`` plus where to cache.

    cache: SQLite response cache path; empty = ``<label folder>/cache.sqlite``. Point
    several builds at one file to share paid answers between them.
    physics: the ``[label.physics]`` settings of a ``provider = "physics"`` labeller
    (``labelkit.physics``); it labels simulated samples only.
    """

    cache: str = ""
    physics: PhysicsConfig = field(default_factory=PhysicsConfig, metadata=HASH_IF_SET)

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.physics, dict):
            self.physics = PhysicsConfig(**self.physics)

    def vlm_config(self) -> LabelConfig | None:
        """The labellers ``vlm_clients`` runs (all but ``LOCAL_LABELERS``), or None."""
        vlm = [lab for lab in self.labelers if lab.provider not in LOCAL_LABELERS]
        if not vlm:
            return None
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(LabelConfig)}
        return LabelConfig(**{**fields, "labelers": vlm})

    @property
    def local_labelers(self) -> list:
        """The labellers this stage runs itself (``LOCAL_LABELERS``), in config order."""
        return [lab for lab in self.labelers if lab.provider in LOCAL_LABELERS]


SET_EXAMPLE = "max_reasks=1"
"""The ``--set`` example of ``labelkit label --help`` (a test runs it)."""

STAGE = StageSpec(
    "label",
    "label",
    LabelStageConfig,
    reads={"annotated": "annotate"},
    help="K order labels per sample from VLMs or the offline labeller",
    input_help="an annotate folder, or a benchmark folder (relabel its scenes)",
)


def _provider_names() -> list[str]:
    from vlm_clients.providers import PROVIDERS

    return ["offline", *LOCAL_LABELERS, *PROVIDERS]


def add_arguments(parser) -> None:
    """``labelkit label``'s own flags: they override every labeller of ``[label]``."""
    parser.add_argument(
        "--provider", help=f"{' | '.join(_provider_names())} (overrides the config)"
    )
    parser.add_argument("--base-url")
    parser.add_argument("--model")
    parser.add_argument("--api-key-env", help="NAME of the environment variable holding the key")
    parser.add_argument("--samples", type=int, help="labels per sample (K)")
    parser.add_argument("--concurrency", type=int)


def apply_arguments(cfg: LabelStageConfig, args) -> LabelStageConfig:
    """``--provider``, ``--model`` etc. override the ``[label]`` config for every labeller."""
    from vlm_clients.config import apply_overrides

    known = _provider_names()
    if args.provider is not None and args.provider not in known:
        raise UsageError(f"--provider {args.provider}: unknown; expected one of {', '.join(known)}")
    samples = args.samples
    if args.provider == "physics" and samples is None:
        samples = 1  # one deterministic ranking per sample
    for flag in ("samples", "concurrency"):
        value = getattr(args, flag)
        if value is not None and value < 1:
            raise UsageError(f"--{flag} {value}: expected an integer >= 1")
    try:
        return apply_overrides(
            cfg,
            provider=args.provider,
            base_url=args.base_url,
            model=args.model,
            api_key_env=args.api_key_env,
            samples=samples,
            concurrency=args.concurrency,
        )
    except ValueError as e:
        raise UsageError(f"label flags: {e}") from None


LOCAL_LABELERS: dict[str, str] = {
    "physics": "labelkit.physics.labeller",
}
"""provider -> module of a labeller this stage runs itself, one line each (the others go
through ``vlm_clients``). The module defines ``plan_extra(cfg, scenes, annotated) ->
dict`` (checked before anything is written; merged into the stage plan's ``extra``) and
``label_rows(labeler, cfg, plan, annotations, earlier, stats)``: the label rows of one
shard, given the shard's annotate rows and the rows of the labellers that ran before."""


def cache_path(cfg: LabelStageConfig, out_dir: Path) -> Path:
    return Path(cfg.cache) if cfg.cache else Path(out_dir) / "cache.sqlite"


def prepare(cfg: LabelStageConfig, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    from vlm_clients.calls import MissingCredentials, check_credentials

    vlm = cfg.vlm_config()
    try:  # before any request, file or cache is written
        if vlm is not None:
            check_credentials(vlm)
    except MissingCredentials as e:
        raise UsageError(str(e)) from None
    return _plan(cfg, out_dir, inputs)


def _plan(cfg: LabelStageConfig, out_dir: Path, inputs: dict[str, Path]) -> StagePlan:
    """The stage plan without the credentials check (``--plan`` sends nothing, so it needs
    no key)."""
    from labelkit.manifest import manifest_input, read_manifest

    annotated = Path(inputs["annotated"])
    given = read_manifest(annotated) or {}
    if given.get("stage") == "aggregate":  # a benchmark: relabel the scenes behind it
        annotated = manifest_input(annotated, "annotated")
    num = input_shards(annotated, "annotate")
    scenes = str(manifest_input(annotated, "scenes"))
    extra = {"_cache": str(cache_path(cfg, out_dir).resolve())}
    for provider in dict.fromkeys(lab.provider for lab in cfg.local_labelers):
        extra.update(_local(provider).plan_extra(cfg, Path(scenes), annotated))
    return StagePlan(
        num_shards=num,
        inputs={"annotated": str(annotated.absolute()), "scenes": scenes},
        extra=extra,
    )


def _local(provider: str):
    import importlib

    return importlib.import_module(LOCAL_LABELERS[provider])


def attributes_for_prompt(objects: list[dict]) -> list[dict]:
    """Annotated object dicts -> the prompt template's per-object fields."""
    out = []
    for o in objects:
        a = o.get("attributes")
        if a is None:
            continue  # an object without a box cannot be described (real data, unfitted)
        out.append(prompt_row(int(o["id"]), ObjectAttributes(**a)))
    return out


def build_requests(cfg: LabelStageConfig, plan: StagePlan, index: int) -> list:
    from labelkit.images import scene_rows
    from vlm_clients.labels import make_request

    cfg = cfg.vlm_config() if isinstance(cfg, LabelStageConfig) else cfg
    if cfg is None:
        return []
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
        described = attributes_for_prompt(ann["objects"])
        requests.append(
            make_request(
                ann["sample_id"],
                rgb,
                inst,
                described,
                cfg,
                reference_order=reference_order(ann, described),
            )
        )
    return requests


def reference_order(ann: dict, described: list[dict]) -> list[int]:
    """The annotate row's SPH order over the objects the prompt describes (those that carry
    a fit): an annotate folder written before unfitted objects left the SPH order still
    lists them, and a ranking that names an id the prompt does not is invalid."""
    ids = {d["id"] for d in described}
    return [int(i) for i in ann["sph_order"] if int(i) in ids]


def unfitted_objects(annotations: list[dict]) -> int:
    """Objects of these annotate rows that carry no fit (``ObjectRecord.fitted``): left out
    of every prompt and order, counted in the summary (``unfitted``)."""
    return sum(not ObjectRecord.from_dict(o).fitted for ann in annotations for o in ann["objects"])


def shard_rows(cfg: LabelStageConfig, plan: StagePlan, index: int, stats: dict):
    rows = list(_vlm_rows(cfg, plan, index, stats))
    yield from rows
    annotations = read_table(require_input(plan.inputs["annotated"], index)).to_pylist()
    unfitted = unfitted_objects(annotations)
    if unfitted:
        stats["unfitted"] = unfitted
    if not cfg.local_labelers:
        return
    for lab in cfg.local_labelers:
        local = list(_local(lab.provider).label_rows(lab, cfg, plan, annotations, rows, stats))
        rows += local
        yield from local


def _vlm_rows(cfg: LabelStageConfig, plan: StagePlan, index: int, stats: dict):
    from vlm_clients.engine import label_requests

    vlm = cfg.vlm_config()
    if vlm is None:
        return
    requests = build_requests(cfg, plan, index)
    result = label_requests(requests, vlm, Path(plan.extra["_cache"]), progress=False)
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


def finalize(cfg: LabelStageConfig, plan: StagePlan, out_dir: Path) -> None:
    """Once every shard is committed: a label folder that holds labels but not one valid
    label would give an empty benchmark, so it is refused (exit 2) with the labellers'
    most common complaint; the labels stay, so a rerun asks nothing again."""
    from labelkit.errors import EmptyOutput

    table = read_table(out_dir, columns=["valid", "error"])
    if table.num_rows == 0 or any(table.column("valid").to_pylist()):
        return None
    errors = Counter(e or "no ranking" for e in table.column("error").to_pylist())
    (error, n), *_ = errors.most_common(1)
    every = "every label" if n == table.num_rows else f"{n} labels"
    raise EmptyOutput(
        f"{out_dir}: 0 of {table.num_rows} labels valid: {every} said {error!r}"
        + _no_fit_note(plan, error)
        + "; nothing to aggregate (each label's error is in the `error` column)"
    )


def _no_fit_note(plan: StagePlan, error: str) -> str:
    """`` (id 17: no fit)`` when the ids a label's ``unknown ids [...]`` names are objects
    of the annotate folder that carry no fit; "" otherwise."""
    found = re.search(r"unknown ids \[([^\]]*)\]", error)
    named = {int(x) for x in re.findall(r"\d+", found.group(1))} if found else set()
    if not named:
        return ""
    unfitted = {
        int(o["id"])
        for ann in read_table(plan.inputs["annotated"], columns=["objects"]).to_pylist()
        for o in ann["objects"]
        if not ObjectRecord.from_dict(o).fitted
    }
    if not named <= unfitted:
        return ""
    return f" (id{'s' if len(named) > 1 else ''} {', '.join(map(str, sorted(named)))}: no fit)"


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
        if lab.physical:
            continue  # no requests: its cost is core-seconds (``labelkit.plan``)
        n = samples * lab.samples
        requests += n
        cost += (
            n
            * (tokens_in * lab.price_input_per_mtok + tokens_out * lab.price_output_per_mtok)
            / 1e6
        )
    return CostEstimate(requests, cost, all(not lab.needs_network for lab in cfg.labelers))


def print_plan(cfg: LabelStageConfig, inputs: dict[str, Path], out_dir: Path) -> None:
    """``labelkit label --plan``: requests, tokens, cost and cache hits; sends nothing."""
    from vlm_clients.calls import plan as plan_requests

    stage_plan = _plan(cfg, out_dir, inputs)
    vlm = cfg.vlm_config()
    total = None
    for i in range(stage_plan.num_shards if vlm is not None else 0):
        summary = plan_requests(
            build_requests(cfg, stage_plan, i), vlm, Path(stage_plan.extra["_cache"])
        )
        total = summary if total is None else _add(total, summary)
    for lab in cfg.local_labelers:
        print(f"label plan: {lab.name} ({lab.provider}) runs here: no requests, no cost")
    if total is None:
        if vlm is not None:
            print("nothing to label")
        return
    unpriced = [lab.name for lab in vlm.labelers if _unpriced(lab)]
    cost = (
        "price not set ([[label.labelers]] price_input_per_mtok, price_output_per_mtok of "
        + ", ".join(unpriced)
        + ")"
        if unpriced
        else f"~${total.est_cost_usd:.2f}"
    )
    print(
        f"label plan: {total.labels} labels, {total.cached} cached, {total.to_send} to send, "
        f"~{total.est_input_tokens} input + {total.est_output_tokens} output tokens, {cost}"
    )
    for line in _key_lines(vlm):
        print(f"label plan: {line}")


def _unpriced(lab) -> bool:
    """A labeller that sends requests but has no price: its cost cannot be estimated."""
    return not lab.simulated and lab.price_input_per_mtok == 0 and lab.price_output_per_mtok == 0


def _key_lines(vlm) -> list[str]:
    """What a real run would refuse for lack of a key (``--plan`` itself needs none)."""
    from vlm_clients.calls import MissingCredentials, check_credentials

    try:
        check_credentials(vlm)
    except MissingCredentials as e:
        return [f"a run would stop here: {e}"]
    return []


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
