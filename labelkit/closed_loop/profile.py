"""Where an episode's time goes: physics steps and seconds per phase.

``PhaseProfiler`` wraps, for the duration of a ``with`` block, the closed loop's phase
functions (scene build, fill, the first settle, pre-pick and approach, lift, press-on,
the settle after an attempt, replanning) and the client's ``stepSimulation``. Each phase
records its calls, its physics steps, the seconds spent inside ``stepSimulation`` and
its exclusive wall seconds; the difference is the phase's Python overhead (pose and
velocity queries, ray tests, constraint updates, numpy). Phases nest: a step counts for
the innermost open phase.

It patches module attributes, so it is for benchmarks and diagnostics only (one
episode at a time, in one process); outcomes are unchanged by it.
"""

from __future__ import annotations

import time
from collections import defaultdict
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from unittest import mock

PHASES = (
    "build",
    "fill",
    "initial_settle",
    "approach",
    "lift",
    "press",
    "settle",
    "plan",
    "trial_world",
)


@dataclass
class PhaseStats:
    calls: int = 0
    steps: int = 0
    step_s: float = 0.0
    total_s: float = 0.0

    @property
    def python_s(self) -> float:
        return max(self.total_s - self.step_s, 0.0)


@dataclass
class PhaseProfiler:
    """Phase name -> ``PhaseStats``; ``steps_bodies`` samples (bodies, seconds per step)."""

    stats: dict[str, PhaseStats] = field(default_factory=lambda: defaultdict(PhaseStats))
    _stack: list[list] = field(default_factory=list)
    step_samples: list[tuple[int, int, float]] = field(default_factory=list)
    """(bodies, contacts, seconds) of every 50th physics step."""

    def _enter(self, name: str) -> None:
        now = time.perf_counter()
        if self._stack:
            frame = self._stack[-1]
            self.stats[frame[0]].total_s += now - frame[1]
        self._stack.append([name, now])
        self.stats[name].calls += 1

    def _exit(self) -> None:
        now = time.perf_counter()
        name, since = self._stack.pop()
        self.stats[name].total_s += now - since
        if self._stack:
            self._stack[-1][1] = now

    def wrap(self, name: str, fn):
        def wrapped(*args, **kwargs):
            self._enter(name)
            try:
                return fn(*args, **kwargs)
            finally:
                self._exit()

        return wrapped

    def step_wrapper(self, client, step):
        count = [0]

        def stepped(*args, **kwargs):
            t0 = time.perf_counter()
            out = step(*args, **kwargs)
            dt = time.perf_counter() - t0
            phase = self._stack[-1][0] if self._stack else "other"
            s = self.stats[phase]
            s.steps += 1
            s.step_s += dt
            count[0] += 1
            if count[0] % 50 == 0:
                bodies = client.getNumBodies()
                contacts = len(client.getContactPoints())
                self.step_samples.append((bodies, contacts, dt))
            return out

        return stepped

    @contextmanager
    def patched(self, extra: tuple = ()):
        """Install the phase wrappers of the closed loop for the block. ``extra``: more
        ``(module, function name, phase)`` to time, e.g. the physics labeller's
        ``(labelkit.physics.trial, "build_world", "trial_world")`` (the physics labeller
        sits above the closed loop, so the closed loop does not import it)."""
        from generators.bullet import BulletClient
        from generators.sim import fill
        from labelkit.closed_loop import episode
        from labelkit.picking import attempt as pick

        original_getattr = BulletClient.__getattr__
        profiler = self

        def getattr_with_timer(client, name):
            bound = original_getattr(client, name)
            if name == "stepSimulation":
                bound = profiler.step_wrapper(client, bound)
                client.__dict__[name] = bound
            return bound

        targets = [
            (fill, "fill_workspace", "fill"),
            (episode, "_initial_settle", "initial_settle"),
            (pick, "_execute", "approach"),
            (pick, "_lift", "lift"),
            (pick, "_press_on", "press"),
            (episode, "_after_action", "settle"),
            (episode, "_replan", "plan"),
            *extra,
        ]
        import generators.sim.scene as sim_scene

        with ExitStack() as stack:
            stack.enter_context(mock.patch.object(BulletClient, "__getattr__", getattr_with_timer))
            stack.enter_context(
                mock.patch.object(
                    sim_scene, "build_scene", self.wrap("build", sim_scene.build_scene)
                )
            )
            for module, attr, name in targets:
                stack.enter_context(
                    mock.patch.object(module, attr, self.wrap(name, getattr(module, attr)))
                )
            # a trial's settle is the physics labeller's "settle" phase
            from labelkit.picking.world import EvalWorld

            settle = EvalWorld.settle

            def trial_settle(world, sim):
                if self._stack and self._stack[-1][0] not in ("initial_settle", "settle"):
                    return self.wrap("settle", settle)(world, sim)
                return settle(world, sim)

            stack.enter_context(mock.patch.object(EvalWorld, "settle", trial_settle))
            yield self

    def table(self, cpu_s: float | None = None) -> str:
        """A Markdown table of the phases (steps, step seconds, Python seconds)."""
        total_steps = sum(s.steps for s in self.stats.values()) or 1
        total_s = sum(s.total_s for s in self.stats.values()) or 1.0
        lines = [
            "| phase | calls | steps | steps / call | ms / step | step s | python s | share of time |",
            "|---|---|---|---|---|---|---|---|",
        ]
        order = [p for p in PHASES if p in self.stats] + [p for p in self.stats if p not in PHASES]
        for name in order:
            s = self.stats[name]
            per_step = 1e3 * s.step_s / s.steps if s.steps else float("nan")
            lines.append(
                f"| {name} | {s.calls} | {s.steps} | {s.steps / max(s.calls, 1):.0f} | "
                f"{per_step:.2f} | {s.step_s:.2f} | {s.python_s:.2f} | "
                f"{100 * s.total_s / total_s:.0f} % |"
            )
        lines.append(
            f"| **total** | | {total_steps} | | "
            f"{1e3 * sum(s.step_s for s in self.stats.values()) / total_steps:.2f} | "
            f"{sum(s.step_s for s in self.stats.values()):.2f} | "
            f"{sum(s.python_s for s in self.stats.values()):.2f} | "
            f"{total_s:.1f} s wall{'' if cpu_s is None else f', {cpu_s:.1f} CPU-s'} |"
        )
        return "\n".join(lines)

    def step_cost_table(self) -> str:
        """ms per step binned by the number of bodies (from every 50th step)."""
        bins: dict[int, list[float]] = defaultdict(list)
        contacts: dict[int, list[int]] = defaultdict(list)
        for bodies, n_contacts, dt in self.step_samples:
            key = 10 * (bodies // 10)
            bins[key].append(dt)
            contacts[key].append(n_contacts)
        lines = ["| bodies | samples | median contacts | median ms / step |", "|---|---|---|---|"]
        for key in sorted(bins):
            ts = sorted(bins[key])
            cs = sorted(contacts[key])
            lines.append(
                f"| {key}-{key + 9} | {len(ts)} | {cs[len(cs) // 2]} | "
                f"{1e3 * ts[len(ts) // 2]:.2f} |"
            )
        return "\n".join(lines)
