"""Shared fixtures: the paper's config and its calibration, computed once."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

# Keep the calibration cache of the tests away from the user's.
os.environ.setdefault("PIEZOCTL_CACHE_DIR", tempfile.mkdtemp(prefix="piezoctl-test-cache-"))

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
