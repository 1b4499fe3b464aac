"""``run_eval``: an evaluation (every episode of an ``EvalConfig``) through the runner.

The episodes are the shards of the ``eval`` stage (``labelkit.stages.evaluate``), run by
``labelkit.runner`` on the executor of ``EvalConfig.executor`` like a build's shards.
"""

from __future__ import annotations

from pathlib import Path

from labelkit.closed_loop.config import EvalConfig
from labelkit.closed_loop.run import EvalReport, check_episodes, write_config
from labelkit.closed_loop.scenes import SceneSource
from labelkit.errors import StepFailed
from labelkit.stages.evaluate import prepare


def run_eval(cfg: EvalConfig, out_dir: str | Path, scenes: SceneSource | None = None) -> EvalReport:
    """Run (or resume) the evaluation and write logs and tables under ``out_dir``.

    Episodes are the shards of the ``eval`` stage (``labelkit.stages.evaluate``) and run
    through ``labelkit.runner`` on ``cfg.executor`` with ``cfg.workers``: committed
    episodes are skipped, interrupted ones redone, and the tables are rebuilt from the
    logs. Raises ``StepFailed`` when episodes failed (the rest stay committed; a rerun
    retries them) and ``ManifestMismatch`` before any write when ``out_dir`` holds an
    evaluation of another protocol.

    scenes: defaults to ``GeneratedScenes(cfg.scene, cfg.base_seed)`` cached in
    ``OUT/scenes``; tests pass hand-built ``BoxScenes``.
    """
    from labelkit.executors import make_executor
    from labelkit.runner import StageRun, open_run, run_chain

    check_episodes(cfg.episodes)
    out = Path(out_dir)
    plan = prepare(cfg, out, {})  # every policy made: fail fast
    if scenes is not None:
        plan.extra["_scenes"] = scenes
    run = StageRun("eval", cfg, out, plan=plan)
    open_run(run, None, progress=cfg.progress)  # the manifest, checked before any write
    write_config(cfg, out)
    executor = make_executor(
        cfg.executor, cfg.workers, cfg.address or None, inline_one=True, max_retries=RAY_RETRIES
    )
    try:
        summary = run_chain([run], executor, progress=cfg.progress)
    except KeyboardInterrupt:
        executor.terminate()  # Ctrl-C: end the workers now, not after their episodes
        raise
    finally:
        executor.close()
    summary.title = f"eval summary ({out})"
    if summary.failures:
        first = run.failed[0].error.strip().splitlines()[-1]
        raise StepFailed(
            f"{len(run.failed)} of {plan.num_shards} episodes failed (first: {first}); the "
            f"others are committed in {out}: rerun the same command to retry the failed ones"
        )
    return EvalReport(plan.extra["_rows"], out, summary.format())


RAY_RETRIES = 3
"""Ray task retries of an episode (as ``[build] max_retries``): episodes are idempotent."""
