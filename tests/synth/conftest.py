"""Fixtures of the studio's tests: the template (cached build) and one quick studio per
session (``dhmlite synth --quick``)."""

from pathlib import Path

import numpy as np
import pytest

from dhmlite.synth import build_template, load_config, make_studio
from dhmlite.synth.studio import SUBJECT, _rng
from dhmlite.synth.subject import make_subject


@pytest.fixture(scope="session")
def template():
    return build_template(load_config().template)


@pytest.fixture(scope="session")
def subject(template):
    cfg = load_config()
    return make_subject(template, cfg.subject, _rng(cfg, SUBJECT))


@pytest.fixture(scope="session")
def quick_cfg():
    return load_config(quick=True)


@pytest.fixture(scope="session")
def quick_studio(tmp_path_factory, quick_cfg) -> Path:
    out = tmp_path_factory.mktemp("studio") / "quick"
    make_studio(out, quick_cfg, progress=False)
    return out


def edge_pairs(faces):
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)
