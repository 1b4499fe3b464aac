"""VLM order labelling: prompt rendering, httpx provider clients, batch engine, offline labeller.

Entry points for the label stage::

    from vlm_clients import LabelConfig, make_request, label_requests, plan

    reqs = [make_request(s.sample_id, s.rgb, s.instances, attrs, cfg, reference_order=sph)]
    print(plan(reqs, cfg, cache_path))            # nothing sent
    result = label_requests(reqs, cfg, cache_path)  # rows, totals, stopped
"""

from vlm_clients.calls import plan
from vlm_clients.config import (
    LabelConfig,
    LabelerConfig,
    RenderConfig,
    RetryPolicy,
    apply_overrides,
)
from vlm_clients.engine import alabel_requests, label_requests
from vlm_clients.labels import (
    LabelRequest,
    LabelRow,
    LabelRunResult,
    PlanSummary,
    RunTotals,
    make_request,
)
from vlm_clients.prompt_image import render_prompt_image
from vlm_clients.prompt_text import build_prompt_text, prompt_version
from vlm_clients.providers import PROVIDERS

__all__ = [
    "PROVIDERS",
    "LabelConfig",
    "LabelRequest",
    "LabelRow",
    "LabelRunResult",
    "LabelerConfig",
    "PlanSummary",
    "RenderConfig",
    "RetryPolicy",
    "RunTotals",
    "alabel_requests",
    "apply_overrides",
    "build_prompt_text",
    "label_requests",
    "make_request",
    "plan",
    "prompt_version",
    "render_prompt_image",
]
