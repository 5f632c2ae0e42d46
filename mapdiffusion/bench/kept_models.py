"""The refiners ``bench-map`` keeps in ``OUT/models`` and how ``--resume`` takes them up again.

Each refiner is written once its post-training stages are fitted (:func:`save_models`) with the
run's bench config, ``t_trunc``, :func:`training_digest` and torch's random state; :func:`resumed`
loads it only for a run where all of these but the random state match, and restores that state.
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from mapdiffusion.bench import map_methods as mm
from mapdiffusion.bench.map_data import PatchSet

log = logging.getLogger(__name__)


def file_name(method: mm.LearnedMethod) -> str:
    return method.name.replace(":", "_") + ".safetensors"


def save_models(models: dict, folder: Path, extra: dict) -> dict[str, str]:
    """Write each trained refiner of ``models`` (with its fitted gate, end stage and calibrator) to
    ``folder/<method>.safetensors`` (``:`` read as ``_``), ``extra``, the method's flags and torch's
    random state in its metadata; :func:`~mapdiffusion.checkpoint.load_checkpoint` rebuilds it bit
    for bit, so a later run can score a fit after training without training again, and
    :func:`resumed` goes on from it as the run that wrote it did. Returns method name → file name.

    Trained on ``--data``'s scenes, the weights carry that data's licence: keep them beside it.
    """
    from mapdiffusion.checkpoint import save_checkpoint

    folder.mkdir(parents=True, exist_ok=True)
    saved = {}
    rng = base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode("ascii")
    for method, model in models.items():
        meta = {**extra, "method": asdict(method), "torch_rng_state": rng}
        save_checkpoint(model, folder / file_name(method), extra=meta)
        saved[method.name] = file_name(method)
    return saved


def resumed(folder: Path, method: mm.LearnedMethod, keep: dict):
    """The refiner of ``method`` that ``folder`` keeps (:func:`save_models`), in eval mode, if its
    method, bench config, ``t_trunc`` and training digest are this run's (``keep``); else None.

    Loading it restores torch's random state as it was when the refiner was kept, so the refiners
    trained after it start from the weights an uninterrupted run gives them.
    """
    from mapdiffusion.checkpoint import load_checkpoint, read_metadata

    path = folder / file_name(method)
    if not path.exists():
        return None
    extra = read_metadata(path)["extra"]
    want = json.loads(json.dumps({**keep, "method": asdict(method)}, default=float))
    differ = [key for key in want if extra.get(key) != want[key]]
    if differ:
        log.warning("not resuming %s: its %s differ from this run's; training it again", path, differ)
        return None
    model = load_checkpoint(path).eval()
    if "torch_rng_state" in extra:
        state = np.frombuffer(base64.b64decode(extra["torch_rng_state"]), dtype=np.uint8)
        torch.set_rng_state(torch.from_numpy(state.copy()))
    else:
        log.warning("%s keeps no random state: the refiners trained after it start from other weights", path)
    log.info("resumed %s from %s", method.name, path)
    return model


def training_digest(train: PatchSet, online: np.ndarray, joint: np.ndarray, fit_patches: PatchSet) -> str:
    """SHA-256 of what a refiner is trained and fitted on: the training patches, their error draws
    and the post-training fits' patches."""
    digest = hashlib.sha256()
    for array in (train.gt, train.mask, train.classes, train.agents, train.agent_mask, online, joint):
        digest.update(np.ascontiguousarray(array).tobytes())
    for array in (fit_patches.gt, fit_patches.mask, fit_patches.classes):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()
