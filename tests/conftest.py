"""Shared fixtures: the motion library is built once per test session into a temp cache."""

from __future__ import annotations

import pytest

from core.data.library import MotionLibrary, load_library


@pytest.fixture(scope="session")
def library(tmp_path_factory: pytest.TempPathFactory) -> MotionLibrary:
    return load_library(tmp_path_factory.mktemp("cache"))
