"""Simulated clutter scenes: object sets, scene building and settling, rendering, rollouts.

``generate.generate_scene_samples`` is the entry point that the ``generate`` stage calls;
``scene.build_scene`` / ``SimScene`` and ``render.render`` are reused by the closed-loop
evaluator.
"""
