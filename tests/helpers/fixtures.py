"""Fixtures every test can ask for (``pytest_plugins`` in tests/conftest.py registers this module)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import pytest

from a4d_edge.keys import SigningKey

from .runtime import RuntimeProc, running, save_pub
from .toy import TOY_GRAPH


class Peer(NamedTuple):
    """A discovery peer's signing key and its public line on disk (what a runtime trusts)."""

    key: SigningKey
    pub: Path


@pytest.fixture(scope="session")
def toy_graph() -> Path:
    """The committed toy fused graph (tests/fixtures/toy_fused.onnx)."""
    return TOY_GRAPH


@pytest.fixture(scope="session")
def shapes_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small synthetic shapes dataset, made once per session."""
    from a4d_edge.synthetic import make_shapes_dataset

    path: Path = make_shapes_dataset(tmp_path_factory.mktemp("shapes"), n_per_class=16, seed=0)
    return path


@pytest.fixture(scope="module")
def tiny_backbone(tmp_path_factory: pytest.TempPathFactory) -> Callable[[], Any]:
    """A tiny open_clip model with random weights saved to disk, so the real loading code runs (needs torch)."""
    pytest.importorskip("torch")
    pytest.importorskip("open_clip")
    from a4d_edge.backbone import ModelSpec, load_backbone, save_random_weights

    path = save_random_weights("a4d-tiny", tmp_path_factory.mktemp("w") / "tiny.pt", seed=3)
    return lambda: load_backbone(ModelSpec(arch="a4d-tiny", weights=str(path)))


@pytest.fixture()
def peer(tmp_path: Path) -> Peer:
    """A fresh peer key, its ``.pub`` saved in the test's folder."""
    key = SigningKey.generate()
    return Peer(key, save_pub(key, tmp_path / "peer.pub"))


@pytest.fixture()
def start_runtime(tmp_path: Path) -> Callable[..., contextlib.AbstractContextManager[tuple[RuntimeProc, Any]]]:
    """``with start_runtime(port, **config) as (proc, session):`` a runtime process in the test's
    folder and a session connected to it (see :func:`helpers.runtime.running`)."""

    def start(port: int, **kw: Any) -> contextlib.AbstractContextManager[tuple[RuntimeProc, Any]]:
        return running(tmp_path, port, **kw)

    return start
