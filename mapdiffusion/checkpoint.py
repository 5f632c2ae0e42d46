"""Checkpoints: safetensors weights with the config, a format version and the library version."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from mapdiffusion._version import __version__

FORMAT_VERSION = 1
"""Bump when the meaning of saved tensors or config fields changes; :func:`load_checkpoint` refuses
checkpoints from a newer format instead of misreading them."""


def save_checkpoint(model, path: str | Path, extra: dict[str, object] | None = None) -> None:
    """Save a :class:`~mapdiffusion.MapDiffusion` to ``path`` (a ``.safetensors`` file).

    ``extra`` adds JSON-serialisable metadata (for instance the training config), returned by
    :func:`read_metadata` under ``"extra"``.
    """
    from safetensors.torch import save_file

    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    metadata = {
        "format": "mapdiffusion",
        "format_version": str(FORMAT_VERSION),
        "library_version": __version__,
        "config": json.dumps(model.config.to_dict()),
    }
    if extra:
        metadata["extra"] = json.dumps(extra)
    save_file(state, str(path), metadata=metadata)


def read_metadata(path: str | Path) -> dict:
    """The metadata of a checkpoint: format, versions and config (as a dict)."""
    from safetensors import safe_open

    if not Path(path).is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = dict(f.metadata() or {})
    except Exception as e:  # safetensors raises its own error type for a corrupt header
        raise ValueError(
            f"{path} is not a readable safetensors checkpoint ({type(e).__name__}: {e})"
        ) from None
    if meta.get("format") != "mapdiffusion":
        raise ValueError(f"{path} is not a mapdiffusion checkpoint (metadata format={meta.get('format')!r})")
    meta["config"] = json.loads(meta["config"])
    meta["extra"] = json.loads(meta.get("extra", "{}"))
    meta["format_version"] = int(meta["format_version"])
    return meta


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu"):
    """Rebuild the model saved at ``path``; weights are restored bit for bit."""
    from safetensors.torch import load_file

    from mapdiffusion.config import MapDiffusionConfig
    from mapdiffusion.diffusion import MapDiffusion

    meta = read_metadata(path)
    if meta["format_version"] > FORMAT_VERSION:
        raise ValueError(
            f"{path} has checkpoint format {meta['format_version']}, newer than this library's "
            f"{FORMAT_VERSION} (written by mapdiffusion {meta['library_version']}); upgrade mapdiffusion"
        )
    model = MapDiffusion(MapDiffusionConfig.from_dict(meta["config"]))
    state = load_file(str(path), device=str(map_location))
    expected = model.state_dict()
    stale = [
        f"{k} {tuple(v.shape)} (this library: {tuple(expected[k].shape)})"
        for k, v in state.items()
        if k in expected and v.shape != expected[k].shape
    ]
    if stale:
        raise ValueError(
            f"{path} was written by mapdiffusion {meta['library_version']}, whose layers differ in shape "
            f"from this library's: {'; '.join(stale[:4])}{' ...' if len(stale) > 4 else ''}. Load it with "
            "that version, or train (or refit) those parts again: see CHANGELOG.md"
        )
    model.load_state_dict(state)
    return model.to(map_location)
