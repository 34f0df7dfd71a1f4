"""Shared fixtures: the paper's config and its calibration, computed once."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# Keep the tests' calibration cache and fault latch away from the user's: a fault latched
# by a real session must not block the tests, nor a test's fault a real session.
os.environ.setdefault("PIEZOCTL_CACHE_DIR", tempfile.mkdtemp(prefix="piezoctl-test-cache-"))
os.environ["PIEZOCTL_STATE_DIR"] = tempfile.mkdtemp(prefix="piezoctl-test-state-")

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
