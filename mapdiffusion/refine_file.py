"""``mapdiffusion refine``: refine a MapTR / StreamMapNet result file with a trained refiner.

The refined file has the input's layout and every field the input had; only the element points
change (and, with ``spread=True``, each element gains a per-point ``spread`` in metres, the trust
head's predicted error). The refinement is applied as a residual to the file's own coordinates, so
an element the refiner leaves alone comes back with exactly the values it had.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from mapdiffusion.checkpoint import load_checkpoint, read_metadata
from mapdiffusion.data.result_files import read_result_file, write_result_file
from mapdiffusion.geometry import resample_polyline

log = logging.getLogger(__name__)


def _progress(total: int, enabled: bool):
    if enabled:
        try:
            from tqdm import tqdm

            return tqdm(total=total, desc="refine", unit="sample", dynamic_ncols=True)
        except ImportError:
            pass
    return None


@torch.no_grad()
def refine_result_file(
    checkpoint: str | Path,
    input_path: str | Path,
    out_path: str | Path,
    layout: str | None = None,
    batch_size: int = 32,
    num_steps: int = 1,
    spread: bool = False,
    progress: bool = True,
) -> dict:
    """Refine every sample of ``input_path`` and write the result to ``out_path``.

    Elements are refined at the point count the refiner was trained with (``data.num_points`` of
    its training config, else their own): one whose count differs is resampled to it and back.

    Returns:
        A report: samples, elements, and how many the trust head left as they were.

    Raises:
        ValueError: a bad ``batch_size`` or ``num_steps``, ``spread`` with a refiner that has no
            trust head, or a refiner whose codec is not 2-D (x, y).
        ResultFileError: an input that does not fit its layout.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    model = load_checkpoint(checkpoint).eval()
    if num_steps < 1 or num_steps > model.truncation.t_trunc:
        raise ValueError(f"num_steps must lie in [1, t_trunc={model.truncation.t_trunc}], got {num_steps}")
    if model.codec.input_dim != 2:
        raise ValueError(
            f"{checkpoint}: the refiner reads {model.codec.input_dim}-D points; result files hold (x, y)"
        )
    if spread and model.trust is None:
        raise ValueError(f"{checkpoint}: --spread needs a refiner with a trust head (model.trust)")
    trained_p = read_metadata(checkpoint)["extra"].get("train_config", {}).get("data", {}).get("num_points")
    result = read_result_file(input_path, layout)
    tokens = list(result.samples)
    refined: dict[str, list[np.ndarray]] = {}
    spreads: dict[str, list[np.ndarray]] = {}
    held = total = 0
    bar = _progress(len(tokens), progress)
    for s in range(0, len(tokens), batch_size):
        chunk = tokens[s : s + batch_size]
        samples = [result.samples[t] for t in chunk]
        counts = [len(x.points) for x in samples]
        n = max(max(counts), 1)
        p = trained_p or max((len(e) for x in samples for e in x.points), default=2)
        online = np.zeros((len(chunk), n, p, 2), np.float32)
        mask = np.zeros((len(chunk), n), bool)
        classes = np.zeros((len(chunk), n), np.int64)
        for b, x in enumerate(samples):
            for i, e in enumerate(x.points):
                online[b, i] = e if len(e) == p else resample_polyline(e, p)
            mask[b, : counts[b]] = True
            classes[b, : counts[b]] = x.classes
        on = torch.as_tensor(online)
        out = model.refine(
            on,
            element_mask=torch.as_tensor(mask),
            element_class=torch.as_tensor(classes),
            num_steps=num_steps,
        )
        delta = (out.refined - on).double().numpy()
        if out.refined_elements is not None:
            held += int((~out.refined_elements & torch.as_tensor(mask)).sum())
        for b, (token, x) in enumerate(zip(chunk, samples)):
            refined[token], spreads[token] = [], []
            for i, e in enumerate(x.points):
                if len(e) == p:
                    refined[token].append(e + delta[b, i])  # the file's own values plus the correction
                else:
                    refined[token].append(resample_polyline(online[b, i] + delta[b, i], len(e)))
                if spread:
                    sp = out.spread[b, i].double().numpy()
                    spreads[token].append(
                        sp if len(e) == p else np.interp(np.linspace(0, 1, len(e)), np.linspace(0, 1, p), sp)
                    )
            total += counts[b]
        if bar is not None:
            bar.update(len(chunk))
    if bar is not None:
        bar.close()
    write_result_file(result, out_path, refined, spreads if spread else None)
    report = {"samples": len(tokens), "elements": total, "left_alone": held, "layout": result.layout.value}
    log.info("refined %s -> %s: %s", input_path, out_path, report)
    return report
