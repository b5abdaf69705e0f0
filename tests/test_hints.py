"""Every ``agent.config.<key>`` the package names in a message or help text is a real config key."""

from __future__ import annotations

import pathlib
import re

import pytest
from omegaconf import OmegaConf

import navsim_gmf
from navsim_gmf.config import GMFDriveConfig

HINT = re.compile(r"agent\.config\.([A-Za-z_][A-Za-z0-9_.]*[A-Za-z0-9_])")
PACKAGE = pathlib.Path(navsim_gmf.__file__).parent
HINTED = sorted({match for path in PACKAGE.rglob("*.py") for match in HINT.findall(path.read_text())})


def test_the_package_names_config_keys():
    assert "allow_unsafe_pickle" in HINTED and "plan_failure_policy" in HINTED


@pytest.mark.parametrize("key", HINTED)
def test_every_hinted_key_composes(key):
    schema = OmegaConf.structured(GMFDriveConfig)
    assert OmegaConf.select(schema, key, throw_on_missing=False, default="<absent>") != "<absent>", key
