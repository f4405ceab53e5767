"""Fixtures of the edit tests (the scene itself is built in ``_edit_scene.py``)."""

from __future__ import annotations

import pytest
import torch
from _edit_scene import TARGET, make_cameras, make_scene

from realm.scene import Cameras, GaussianScene


@pytest.fixture(scope="module")
def scene() -> GaussianScene:
    return make_scene()


@pytest.fixture(scope="module")
def cameras() -> Cameras:
    return make_cameras()


@pytest.fixture(scope="module")
def target_mask(scene) -> torch.Tensor:
    return scene.attributes["instance_id"] == TARGET
