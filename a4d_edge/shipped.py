"""The shipped default model and the example configs, wherever a4d-edge is installed.

A wheel carries them as package data (``a4d_edge/default_model``: model.onnx, bundle.a4db,
demo_key.pub, MODEL_CARD.md, the architecture JSON; ``a4d_edge/example_configs``: the
``configs/*.toml`` of the checkout). A source checkout or an editable install has them
at ``models/default`` and ``configs/`` instead. Standard library only: the runtime uses it.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

log = logging.getLogger(__name__)

_PACKAGE = Path(__file__).resolve().parent
_CHECKOUT = _PACKAGE.parent

# The shipped model's signing key pair: publicly known (it ships in the repository), so it signs the
# shipped bundle and the demo's bundles and nothing a real robot should trust.
DEMO_KEY = "demo_key.DEMO-ONLY.pem"
DEMO_PUB = "demo_key.pub"
# The files of models/default a robot needs (model.pt and the reports stay in the checkout).
DEFAULT_MODEL_FILES = ("model.onnx", "bundle.a4db", DEMO_PUB, "MODEL_CARD.md", "a4d-small-cnn.json")
# The default model path a config or `a4d-edge run` names (runtime/config.py's default).
DEFAULT_MODEL_REL = Path("models") / "default" / "model.onnx"


def default_model_dir() -> Path | None:
    """The installed package's copy of the default model, else the checkout's models/default; None if neither."""
    for d in (_PACKAGE / "default_model", _CHECKOUT / "models" / "default"):
        if (d / "model.onnx").is_file():
            return d
    return None


def example_configs_dir() -> Path | None:
    """The installed package's copy of the example configs, else the checkout's configs/; None if neither."""
    for d in (_PACKAGE / "example_configs", _CHECKOUT / "configs"):
        if (d / "runtime.example.toml").is_file():
            return d
    return None


def names_default_model(path: str | os.PathLike[str]) -> bool:
    """``path`` is a models/default/model.onnx (relative to the working directory or to a config)."""
    return Path(path).parts[-3:] == DEFAULT_MODEL_REL.parts


def resolve_model(path: str) -> str:
    """``path`` itself, unless it names a models/default/model.onnx that does not exist: then the shipped copy.

    Logs which model is used. Any other missing path is left for the caller's check to refuse.
    """
    if Path(path).is_file() or not names_default_model(path):
        return path
    shipped = default_model_dir()
    if shipped is None:
        return path
    found = str(shipped / "model.onnx")
    log.info("model %s does not exist: using the default model installed with a4d-edge, %s "
             "(`a4d-edge model install-default` copies it, with the example configs, into a folder)", path, found)
    return found


def install_default(dest: str | os.PathLike[str], force: bool = False) -> list[Path]:
    """Write ``dest/models/default/*`` and ``dest/configs/*.toml`` from the package; the written files.

    An existing file is refused (FileExistsError, named) unless ``force``; nothing is written then.
    """
    model_dir, configs_dir = default_model_dir(), example_configs_dir()
    if model_dir is None or configs_dir is None:
        raise FileNotFoundError("this install of a4d-edge carries no default model or example configs "
                                "(reinstall the a4d-edge wheel)")
    root = Path(dest)
    pairs = [(model_dir / n, root / "models" / "default" / n) for n in DEFAULT_MODEL_FILES]
    pairs += [(p, root / "configs" / p.name) for p in sorted(configs_dir.glob("*.toml"))]
    if not force:
        existing = [str(d) for _, d in pairs if d.exists()]
        if existing:
            raise FileExistsError(f"{existing[0]} exists ({len(existing)} of {len(pairs)} files): "
                                  "pass --force to overwrite")
    written = []
    for src, dst in pairs:
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = dst.with_name(dst.name + ".tmp")
        shutil.copyfile(src, tmp)
        os.replace(tmp, dst)
        written.append(dst)
    return written
