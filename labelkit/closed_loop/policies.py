"""Ordering policies for the closed loop, registered by name.

A policy is any object with ``name``, ``privileged`` (reads ground-truth boxes),
``uses_image`` (reads the rendered RGB-D) and ``plan(obs, rng)``: the object ids in the
order it would pick them, or ``targets.Target``s (an image policy's detections: believed
boxes without object ids). Adding a policy is one class plus one entry in ``POLICIES``
(a factory taking the text after ``name:`` or None, and the run's config).

Built in:

- ``sph``: ground truth + the Spatial Priors Heuristic (``priors.sph_order``), GT+SPH.
- ``random``: a uniformly random order from the episode's planner generator.
- ``distance``: nearest object centre to the end effector first (3-D, metres).
- ``height``: highest box top first; a privileged sanity baseline needing no priors.
- ``vlm`` / ``vlm:LABELER``: a labeller of ``EvalConfig.vlm`` (``vlm_clients``) on the
  rendered scene with ground-truth attributes (the offline labeller by default), cached.
- ``model:CHECKPOINT``: the trained OrderMind model (``labelkit.ordermind.predict``);
  privileged or image-based as the checkpoint says.
- ``fit:ORDER`` (``sph``, ``distance``, ``random``, ``vlm``): the paper's two-stage,
  non-privileged baselines (``labelkit.closed_loop.perception``): masks (the render's,
  degraded by ``EvalConfig.perception``) -> depth points -> RANSAC oriented boxes
  (``generators.real.boxfit``) -> ORDER on the fitted boxes; returns detections.

**The surface pick.** An image policy (not ``privileged``: ``fit:*``, an image
``model:*``) may aim at the surface it will touch rather than at its believed box
(``PickConfig.refine``, ``labelkit.picking.surface``). A spec's suffix sets it for that
policy alone: ``fit:sph+surface`` (or ``fit:sph+none``), so one run can hold "Fit+SPH"
and "Fit+SPH, surface pick" as separate rows; the built policy then has ``refine`` set
(``refine_mode`` reads it, else the config's). A privileged policy always aims at its
box: the setting is ignored for it, and a suffix on it is an error.

Optional dependencies (vlm_clients' engine and httpx, torch, the box fitter's open3d)
are imported when the policy is built, so the evaluator itself imports none of them;
``priors`` (numpy only) is imported at the top.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.observation import Observation, to_sample
from labelkit.picking.geometry import box_tops
from labelkit.picking.surface import split_refine
from labelkit.picking.targets import Target
from priors import PriorsConfig, compute_priors, prompt_attributes, sph_order, sph_order_from_priors


@runtime_checkable
class Policy(Protocol):
    """What the episode loop calls once per replanning decision."""

    name: str
    privileged: bool
    uses_image: bool

    def plan(self, obs: Observation, rng: np.random.Generator) -> list[int] | list[Target]:
        """Object ids (or detections as ``Target``s), first pick first. Unknown or
        repeated ids are dropped by the loop."""
        ...


def _objects(obs: Observation, policy: str):
    if obs.objects is None:
        raise ValueError(f"policy {policy!r} is privileged but the observation has no objects")
    return obs.objects


class RandomPolicy:
    """A uniformly random permutation of the objects (the paper's GT+random)."""

    name = "random"
    privileged = True
    uses_image = False

    def plan(self, obs: Observation, rng: np.random.Generator) -> list[int]:
        ids = _objects(obs, self.name).ids
        return [int(i) for i in rng.permutation(ids)]


class DistancePolicy:
    """Closest object centre to the end effector's position first (ties: lower id)."""

    name = "distance"
    privileged = True
    uses_image = False

    def plan(self, obs: Observation, rng: np.random.Generator) -> list[int]:
        objs = _objects(obs, self.name)
        dist = np.linalg.norm(objs.centers - obs.ee_pose[:3], axis=1)  # (N,) m
        order = np.lexsort((objs.ids, dist))
        return [int(objs.ids[k]) for k in order]


class HeightPolicy:
    """Highest box top (m, world) first (ties: lower id)."""

    name = "height"
    privileged = True
    uses_image = False

    def plan(self, obs: Observation, rng: np.random.Generator) -> list[int]:
        objs = _objects(obs, self.name)
        tops = box_tops(objs.centers, objs.quats, objs.extents)
        order = np.lexsort((objs.ids, -tops))
        return [int(objs.ids[k]) for k in order]


class SphPolicy:
    """Ground-truth boxes ordered by the Spatial Priors Heuristic (``priors.sph_order``)."""

    name = "sph"
    privileged = True
    uses_image = False

    def __init__(self) -> None:
        self._order = sph_order
        self._cfg = PriorsConfig()

    def plan(self, obs: Observation, rng: np.random.Generator) -> list[int]:
        order = self._order(_objects(obs, self.name), obs.ee_pose, self._cfg)
        return [int(i) for i in order]


class VlmPolicy:
    """A ``vlm_clients`` labeller ranking the rendered scene with ground-truth attributes.

    The prompt is the labelling stage's (ids drawn on the image, the priors' attributes);
    the offline labeller ranks around the SPH order. ``labeler`` picks one of
    ``EvalConfig.vlm.labelers`` by name (default: the first); one answer per decision,
    cached in the SQLite response cache ``EvalConfig.vlm_cache`` (in memory when empty),
    so a rerun pays nothing twice. The sample id of a decision names the scene and the
    decision, and the offline labeller's seed derives from it.
    """

    privileged = True
    uses_image = True

    def __init__(self, labeler: str | None, cfg: EvalConfig) -> None:
        import dataclasses

        try:
            from vlm_clients.engine import label_requests
        except ImportError as e:
            raise RuntimeError(f"policy 'vlm' needs vlm_clients.engine: {e}") from e
        labs = [lab for lab in cfg.vlm.labelers if labeler in (None, lab.name)][:1]
        if not labs:
            names = [lab.name for lab in cfg.vlm.labelers]
            raise ValueError(f"policy 'vlm:{labeler}': no such labeller in vlm.labelers {names}")
        one = dataclasses.replace(labs[0], samples=1)
        self._cfg = dataclasses.replace(cfg.vlm, labelers=[one])
        self._label = label_requests
        self._priors = PriorsConfig()
        self._cache = cfg.vlm_cache or None
        self.name = f"vlm:{one.name}"

    def plan(self, obs: Observation, rng: np.random.Generator) -> list[int]:
        from vlm_clients.labels import make_request

        objs = _objects(obs, self.name)
        if obs.frame is None:
            raise ValueError("policy 'vlm' needs a rendered frame")
        priors = compute_priors(objs, obs.ee_pose, self._priors)
        request = make_request(
            f"eval-{obs.scene_key}-d{obs.decision:03d}",
            obs.frame.rgb,
            obs.frame.instances,
            prompt_attributes(priors),
            self._cfg,
            reference_order=[int(i) for i in sph_order_from_priors(priors)],
        )
        rows = self._label([request], self._cfg, self._cache, progress=False).rows
        return [int(i) for i in rows[0].ranking] if rows else []


class ModelPolicy:
    """The trained OrderMind model from a checkpoint (``labelkit.ordermind.predict``).

    The checkpoint says whether it reads GT boxes (privileged: the plan names object ids)
    or only RGB-D; either way it receives the observation as a ``Sample``. An image
    model's plan is its detections as ``Target``s, with the boxes it predicted: no
    ground truth and no instance masks reach it, and a detection that matches no object
    is attempted like any other (it ends ``missed``).
    """

    uses_image = True

    def __init__(self, checkpoint: str | None, cfg: EvalConfig) -> None:
        if not checkpoint:
            raise ValueError("policy 'model' needs a checkpoint: model:PATH")
        try:
            from labelkit.ordermind.policy import OrderMindPolicy
        except ImportError as e:  # torch is an optional extra
            raise RuntimeError(f"policy 'model' needs labelkit.ordermind (torch): {e}") from e
        self._model = OrderMindPolicy(checkpoint)
        self.name = f"model:{checkpoint}"
        self.privileged = bool(self._model.predictor.privileged)

    def plan(self, obs: Observation, rng: np.random.Generator) -> list[int] | list[Target]:
        sample = to_sample(obs, obs.objects, f"eval-{obs.scene_key}-d{obs.decision:03d}")
        if self.privileged:
            return [int(i) for i in self._model.plan(sample)]
        return [
            Target(np.array(b.center_world), np.array(b.quat_world), np.array(b.extent),
                   None, f"{b.category} {b.confidence:.2f}")
            for b in self._model.detections(sample)  # masks blanked: a vision model sees none
        ]  # fmt: skip


def _fit_policy(order: str | None, cfg: EvalConfig) -> Policy:
    """``fit:ORDER``: ``perception.FitPolicy`` ordering its boxes with the policy ORDER."""
    from labelkit.closed_loop.perception import FIT_ORDERS, FitPolicy  # open3d, when used

    if not order:
        raise ValueError(f"policy 'fit' needs an order: fit:ORDER, ORDER one of {FIT_ORDERS}")
    if order.partition(":")[0] not in FIT_ORDERS:
        raise ValueError(f"policy 'fit:{order}': unknown order; known: {', '.join(FIT_ORDERS)}")
    return FitPolicy(order, make_policy(order, cfg).plan, cfg.perception)


POLICIES: dict[str, Callable[[str | None, EvalConfig], Policy]] = {
    "sph": lambda arg, cfg: SphPolicy(),
    "random": lambda arg, cfg: RandomPolicy(),
    "distance": lambda arg, cfg: DistancePolicy(),
    "height": lambda arg, cfg: HeightPolicy(),
    "vlm": VlmPolicy,
    "model": ModelPolicy,
    "fit": _fit_policy,
}
"""Name -> factory(argument after ``name:`` or None, the run's config)."""

TAKES_ARGUMENT = ("vlm", "model", "fit")


def make_policy(spec: str, cfg: EvalConfig | None = None) -> Policy:
    """Build a policy from ``name`` or ``name:argument`` (``model:runs/ckpt.pt``), with an
    optional refine suffix (``fit:sph+surface``; see the module docs)."""
    base, refine = split_refine(spec)
    name, sep, arg = base.partition(":")
    if name not in POLICIES:
        raise ValueError(f"unknown policy {spec!r}; known: {', '.join(sorted(POLICIES))}")
    if sep and name not in TAKES_ARGUMENT:
        raise ValueError(f"policy {name!r} takes no argument, got {spec!r}")
    policy = POLICIES[name](arg if sep else None, cfg if cfg is not None else EvalConfig())
    if refine is not None:
        if policy.privileged:
            raise ValueError(
                f"policy {spec!r}: the +{refine} suffix is for image policies (fit:*, an "
                f"image model:*); {base!r} reads ground-truth boxes and aims at them"
            )
        policy.name = spec
        policy.refine = refine
    return policy


def refine_mode(policy: Policy, cfg: EvalConfig) -> str:
    """The aim of ``policy``'s picks (a ``REFINES`` value): ``none`` for a privileged
    policy; else its spec's suffix, else ``cfg.pick.refine``."""
    if policy.privileged:
        return "none"
    return getattr(policy, "refine", None) or cfg.pick.refine
