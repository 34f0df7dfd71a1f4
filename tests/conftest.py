"""Shared fixtures: the paper's config and its calibration, computed once."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest

_CREATED: list[str] = []


def _tmp(prefix: str) -> str:
    path = tempfile.mkdtemp(prefix=prefix)
    _CREATED.append(path)
    return path


# Keep the tests' calibration cache and fault latch away from the user's: a fault latched
# by a real session must not block the tests, nor a test's fault a real session.
if not os.environ.get("PIEZOCTL_CACHE_DIR"):
    os.environ["PIEZOCTL_CACHE_DIR"] = _tmp("piezoctl-test-cache-")
os.environ["PIEZOCTL_STATE_DIR"] = _tmp("piezoctl-test-state-")


def pytest_sessionfinish(session, exitstatus):
    """Remove the folders made above: a test run leaves nothing in /tmp."""
    for path in _CREATED:
        shutil.rmtree(path, ignore_errors=True)

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "configs" / "paper.yaml"


@pytest.fixture(scope="session")
def paper_cfg():
    from piezoctl.config import load_config

    return load_config(PAPER)


@pytest.fixture(scope="session")
def paper_cal(paper_cfg):
    from piezoctl.experiment.calibrate import calibrate

    return calibrate(paper_cfg)
