"""Shared fixtures: isolated environment (no API keys leak into tests), asset paths, and
one tiny build per session (``tiny_build``) that tests copy (``tests.fixtures.copy_build``)
rather than build again. Factories live in ``tests/fixtures``."""

from __future__ import annotations

import os
import random
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
ASSETS = SHARED / "assets"

_SECRET_VARS = (
    "OPENAI_API_KEY",
    "ANTHROPIC_API_KEY",
    "GEMINI_API_KEY",
    "GOOGLE_API_KEY",
    "OPENROUTER_API_KEY",
    "DASHSCOPE_API_KEY",
)


@pytest.fixture(autouse=True)
def _isolated_env(monkeypatch, tmp_path):
    for name in _SECRET_VARS:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("LP_NUM_THREADS", os.environ.get("LP_NUM_THREADS", "1"))
    monkeypatch.setenv("LABELKIT_CACHE_DIR", str(tmp_path / "cache"))
    yield


@pytest.fixture
def assets() -> Path:
    if not ASSETS.is_dir():
        pytest.skip(f"shared assets not found at {ASSETS}")
    return ASSETS


@pytest.fixture(scope="session")
def tiny_build(tmp_path_factory) -> Path:
    """``labelkit build`` of ``tests.fixtures.tiny_config()`` (6 samples, every stage), made
    once per session. Read it, or copy it (``copy_build``) before changing anything."""
    from tests.fixtures import labelkit, tiny_config

    tmp = tmp_path_factory.mktemp("tiny-build")
    out = tmp / "out"
    assert labelkit("build", tiny_config(tmp), "--out", out, "--workers", "1") == 0
    return out


def pytest_addoption(parser) -> None:
    parser.addoption(
        "--shuffle-seed",
        type=int,
        default=None,
        help="run the test modules, and the tests within each, in an order shuffled with "
        "this seed (no test may depend on what another left behind)",
    )


def pytest_collection_modifyitems(config, items) -> None:
    """``--shuffle-seed S``: shuffle the modules' order and each module's tests (a module
    stays together, so its module-scoped fixtures are built once)."""
    seed = config.getoption("--shuffle-seed")
    if seed is None:
        return
    rng = random.Random(seed)
    modules: dict[str, list] = {}
    for item in items:
        modules.setdefault(item.nodeid.split("::")[0], []).append(item)
    order = list(modules)
    rng.shuffle(order)
    items[:] = []
    for name in order:
        group = modules[name]
        rng.shuffle(group)
        items.extend(group)
