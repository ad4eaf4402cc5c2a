"""Load an open_clip architecture with weights from a local file (torch side).

Nothing here reaches for the network: a hub name (``openai``, ``laion2b_...``) is only
accepted when open_clip finds it in the local cache with the hub forced offline.
Supported weight files: an open_clip ``pretrained=`` checkpoint, a plain state dict, or
the A4D checkpoint layout (a full open_clip state dict saved with ``torch.save``, possibly
under a ``state_dict``/``model`` key, possibly with a ``module.`` prefix).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .cliutil import quiet_open_clip
from .config import path_field
from .errors import UserInputError
from .method import AxisSet
from .preprocess import PreprocessCfg
from .vocabulary import AffordancePrompt

log = logging.getLogger(__name__)

CONFIG_DIR = Path(__file__).resolve().parent / "model_configs"


@dataclass
class ModelSpec:
    """Which model to build and from which file; data, so it lives in TOML configs."""

    arch: str = "ViT-B-32"
    weights: str | None = path_field(None)  # local file; None = random init (tests, from-scratch training)
    quick_gelu: bool | None = None      # None: from the arch name / weights (OpenAI weights need it)
    config_file: str | None = path_field(None)  # extra open_clip JSON model config to register
    image_size: int | None = None       # override the config's input size
    preprocess: dict = field(default_factory=dict)  # overrides of the preprocess config
    seed: int = 0                       # for random init

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Backbone:
    model: Any               # open_clip CLIP / CustomTextCLIP (torch.nn.Module; torch is an optional extra)
    tokenizer: Any
    preprocess: PreprocessCfg
    spec: ModelSpec
    embed_dim: int

    def encoder_fingerprint(self) -> str:
        return state_fingerprint(self.model.visual.state_dict())

    def text_embeddings(self, texts: list[str]) -> np.ndarray:
        import torch

        self.model.eval()
        with torch.no_grad():
            z = self.model.encode_text(self.tokenizer(texts))
        return z.float().numpy()

    def axes(self, prompts: list[AffordancePrompt]) -> AxisSet:
        z_pos = self.text_embeddings([p.positive for p in prompts])
        z_neg = self.text_embeddings([p.negative for p in prompts])
        return AxisSet.from_text_embeddings([p.name for p in prompts], z_pos, z_neg)


def state_fingerprint(state_dict) -> str:
    """sha256 over tensor names and float32 bytes, in name order: the encoder's identity."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name]
        h.update(name.encode())
        h.update(t.detach().cpu().float().contiguous().numpy().tobytes())
    return h.hexdigest()


def register_configs(extra: str | None = None) -> None:
    import open_clip

    open_clip.add_model_config(CONFIG_DIR)
    if extra:
        if not Path(extra).exists():
            raise FileNotFoundError(f"model config {extra} does not exist")
        open_clip.add_model_config(extra)


def _read_state_dict(path: Path) -> dict:
    import torch

    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return load_file(str(path))
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise UserInputError(f"{path}: not a torch checkpoint readable with weights_only=True ({e})") from None
    for key in ("state_dict", "model", "model_state_dict"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not obj:
        raise UserInputError(f"{path}: does not contain a state dict")
    if all(k.startswith("module.") for k in obj):
        obj = {k[len("module."):]: v for k, v in obj.items()}
    return obj


def load_backbone(spec: ModelSpec) -> Backbone:
    import open_clip
    import torch

    register_configs(spec.config_file)
    if spec.arch not in open_clip.list_models():
        known = ", ".join(open_clip.list_models()[:12])
        raise UserInputError(f"unknown architecture {spec.arch!r}; known: {known}, ...")
    quick_gelu = spec.quick_gelu
    if quick_gelu is None:
        quick_gelu = spec.arch.endswith("-quickgelu")
    kwargs: dict[str, Any] = dict(force_quick_gelu=bool(quick_gelu) and not spec.arch.endswith("-quickgelu"))
    if spec.image_size:
        kwargs["force_image_size"] = spec.image_size
    forced = {k: v for k, v in (spec.preprocess or {}).items() if k != "interpolation"}  # ours: applied below
    if forced:
        kwargs["force_preprocess_cfg"] = forced
    torch.manual_seed(spec.seed)
    weights = spec.weights
    if weights is not None and not Path(weights).exists():
        if os.sep in weights or weights.endswith((".pt", ".pth", ".bin", ".safetensors")):
            raise FileNotFoundError(f"weights file {weights} does not exist")
        # a hub tag: only from the local cache
        os.environ["HF_HUB_OFFLINE"] = "1"
        try:
            model = open_clip.create_model(spec.arch, pretrained=weights, **kwargs)
        except Exception as e:
            raise UserInputError(f"weights {weights!r} is a hub name that is not in the local cache and "
                             f"nothing is downloaded here; pass a local file instead ({type(e).__name__})") from None
    else:
        with quiet_open_clip():  # "initialized randomly" comes before local weights load; our own line says which
            model = open_clip.create_model(spec.arch, pretrained=None, **kwargs)
        if weights is not None:
            sd = _read_state_dict(Path(weights))
            try:
                missing, unexpected = model.load_state_dict(sd, strict=False)
            except RuntimeError as e:  # shape mismatches
                first = str(e).split("\n\t")[1] if "\n\t" in str(e) else str(e)[:200]
                raise UserInputError(f"{weights}: does not fit {spec.arch} ({first.strip()}); "
                                 "is it the right architecture?") from None
            # open_clip models register a few non-persistent buffers; real misses are errors
            real_missing = [k for k in missing if not k.endswith(("attn_mask", "position_ids"))]
            if real_missing or unexpected:
                raise UserInputError(f"{weights}: does not fit {spec.arch} (missing {real_missing[:5]}, "
                                 f"unexpected {unexpected[:5]}); is it the right architecture?")
    model.eval()
    tokenizer = open_clip.get_tokenizer(spec.arch)
    pp = open_clip.get_model_preprocess_cfg(model)
    size = pp.get("size", 224)
    size = size[0] if isinstance(size, (tuple, list)) else size
    cfg = PreprocessCfg(size=int(size), mean=tuple(pp.get("mean", (0.48145466, 0.4578275, 0.40821073))),
                        std=tuple(pp.get("std", (0.26862954, 0.26130258, 0.27577711))),
                        interpolation=default_interpolation(spec, pp.get("interpolation", "bicubic")),
                        resize_mode=pp.get("resize_mode", "shortest"))
    embed_dim = int(open_clip.get_model_config(spec.arch)["embed_dim"])
    log.info("loaded %s (%s weights, quick_gelu=%s), input %d px, embedding %d-D",
             spec.arch, weights or "random", quick_gelu, cfg.size, embed_dim)
    return Backbone(model, tokenizer, cfg, spec, embed_dim)


def is_project_arch(arch: str) -> bool:
    """One of the project's own architectures (``a4d_edge/model_configs``), trained on its OpenCV resize."""
    return (CONFIG_DIR / f"{arch}.json").is_file()


def default_interpolation(spec: ModelSpec, open_clip_interpolation: str) -> str:
    """The resize a model's pixels go through (docs/design.md §2: preprocessing drift flips decisions).

    An explicit ``spec.preprocess["interpolation"]`` wins. The project's own architectures
    keep OpenCV's filter they were trained with; any other open_clip architecture gets
    open_clip's own transform (``pil_bicubic`` / ``pil_bilinear``: Pillow's antialiased
    filter and torchvision's crop arithmetic), which its checkpoints were trained on.
    """
    from .preprocess import PIL_INTERPOLATION

    explicit = (spec.preprocess or {}).get("interpolation")
    if explicit:
        return str(explicit)
    if is_project_arch(spec.arch):
        return open_clip_interpolation
    pil = f"pil_{open_clip_interpolation}"
    return pil if pil in PIL_INTERPOLATION else open_clip_interpolation


def uses_quick_gelu(model) -> bool:
    """True if the transformer blocks use QuickGELU (what OpenAI weights were trained with)."""
    from open_clip.transformer import QuickGELU

    return any(isinstance(m, QuickGELU) for m in model.modules())


def save_random_weights(arch: str, path: str | os.PathLike, seed: int = 0, layout: str = "state_dict",
                        quick_gelu: bool = False) -> Path:
    """Write random weights for ``arch`` to disk, as an A4D checkpoint or plain state dict."""
    import torch

    bb = load_backbone(ModelSpec(arch=arch, seed=seed, quick_gelu=quick_gelu))
    sd = bb.model.state_dict()
    obj = {"state_dict": {"module." + k: v for k, v in sd.items()}, "epoch": 0} if layout == "a4d" else sd
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(obj, path)
    return path


def describe(bb: Backbone) -> str:
    return json.dumps({"arch": bb.spec.arch, "embed_dim": bb.embed_dim, "preprocess": bb.preprocess.to_dict()})
