"""Optional imports: a module of a missing extra is one line naming the ``pip install`` to run (exit 2).

Every command that needs an extra imports it through :func:`require`; ``a4d_edge.cli`` turns
a ``ModuleNotFoundError`` of a module listed in :data:`EXTRA_OF` that escapes a command into
the same line. Standard library only: the runtime uses it.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from .errors import UserInputError

# Top-level module → the extra of pyproject.toml that installs it.
EXTRA_OF: dict[str, str] = {
    "torch": "train", "torchvision": "train", "open_clip": "train", "onnx": "train", "onnxscript": "train",
    "sklearn": "train", "matplotlib": "train", "tqdm": "train",
    "pybullet": "sim",
    "rosbags": "ros", "mcap": "ros",
    "openvino": "openvino", "nncf": "openvino",
    "starlette": "console", "uvicorn": "console", "jinja2": "console", "multipart": "console",
    "python_multipart": "console", "itsdangerous": "console",
}


class MissingExtra(UserInputError):
    """A command needs a module of an extra this install lacks."""

    def __init__(self, what: str, module: str, extra: str) -> None:
        self.module, self.extra = module, extra
        super().__init__(f"{what} needs the '{extra}' extra: pip install 'a4d-edge[{extra}]' "
                         f"({module} is not installed)")


def require(module: str, what: str, extra: str | None = None) -> ModuleType:
    """``import module``; if it (or a module it needs) is missing, :class:`MissingExtra` for ``what``.

    ``extra`` defaults to the one :data:`EXTRA_OF` names for the module's top-level package.
    """
    try:
        return importlib.import_module(module)
    except ImportError as e:
        name = e.name if isinstance(e, ModuleNotFoundError) and e.name else module
        top = name.split(".")[0]
        chosen = extra or EXTRA_OF.get(top) or EXTRA_OF.get(module.split(".")[0])
        if chosen is None:
            raise
        raise MissingExtra(what, top, chosen) from e


def missing_extra(e: BaseException, what: str) -> MissingExtra | None:
    """The :class:`MissingExtra` a ``ModuleNotFoundError`` of an extra's module means, else None."""
    if not isinstance(e, ModuleNotFoundError) or not e.name:
        return None
    top = e.name.split(".")[0]
    extra = EXTRA_OF.get(top)
    return MissingExtra(what, top, extra) if extra else None
