"""Train and evaluate the spinous-process detector on simulator frames (``capo-rl train-detector``).

Held-out validation is by phantom variant: the validation phantoms never appear in training, so
the numbers say how the detector does on a spine it has not seen. Per epoch the run writes
``metrics.csv`` and ``checkpoint_last.pt``, keeps ``checkpoint_best.pt`` (best validation AUROC,
then localization error), and at the end ``summary.json``.

Metrics (``evaluate``): detection AUROC of ``P_c`` (rank statistic, no sklearn) for a visible process
(``dataset``'s ``visible``: in view, in contact, its echo at least half the display range above its
shadow) against no process in view (out of the aperture, over a gap, or the lens off the skin), and
against every other frame (``auroc_all``); the same for the coupling label ``present`` (in view, round-trip
coupling >= 0.5: ``auroc_present``); how far ``P_c`` is from the frame's physical
``visibility``; median and 90th-percentile localization error in millimetres on present frames (image
pixels converted with the probe's depth and aperture).

Examples:
    >>> auroc(np.array([0.9, 0.8, 0.3, 0.1]), np.array([True, True, False, False]))
    1.0
    >>> auroc(np.array([0.5, 0.5]), np.array([True, False]))
    0.5
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from capo_rl.algos.choices import DETECTOR_SIZE_NAMES, check_listed
from capo_rl.envs.entities.probe import APERTURE_M, IMAGING_DEPTH_M
from capo_rl.envs.imaging.dataset import DatasetConfig, generate
from capo_rl.envs.imaging.detector import (
    DETECTOR_SIZES,
    gaussian_heatmap_targets,
    heatmap_loss,
    load_detector,
    make_detector,
    predict,
    quality_focal_loss,
    save_checkpoint,
)
from capo_rl.envs.physics.phantom import DETECTOR_TRAIN_SEEDS, DETECTOR_VAL_SEEDS

TARGETS = ("visibility", "coupling", "binary")
check_listed("DETECTOR_SIZE_NAMES", sorted(DETECTOR_SIZE_NAMES), sorted(DETECTOR_SIZES))  # capo-rl train-detector --size


@dataclass(frozen=True)
class DetectorTrainConfig:
    """One training run (the defaults reproduce the shipped small detector)."""

    size: str = "small"
    seed: int = 0
    train_phantoms: tuple[int, ...] = DETECTOR_TRAIN_SEEDS
    val_phantoms: tuple[int, ...] = DETECTOR_VAL_SEEDS
    frames_per_phantom: int = 1000
    epochs: int = 10
    """Passes over the training frames (7500 steps at 24 phantoms; the checkpoint kept is the best on validation)."""
    batch_size: int = 32
    lr: float = 2e-3
    weight_decay: float = 1e-4
    targets: str = "visibility"
    """``"visibility"``: heatmap peaks as high as the process's physical visibility (``dataset.visibility``:
    its echo contrast over the display range), trained with the quality focal loss, so ``P_c`` says how
    clearly a process shows and is ~0 with none in view; ``"coupling"``: peaks as high as the round-trip
    coupling (the detector shipped before, whose ``P_c`` tracked coupling, not visibility); ``"binary"``:
    peaks of 1 on coupled processes only, CenterNet's focal loss (confidence = detectable or not)."""
    init_from: str | None = None
    """A detector checkpoint (``save_checkpoint``'s format, e.g. the shipped ``SHIPPED_DETECTOR``) whose weights the
    run starts from instead of fresh ones: fine-tuning a detector on the frames of a changed world. Its size must be
    ``size``; ``lr`` and ``epochs`` are then the fine-tuning's (smaller than a fresh run's)."""

    def __post_init__(self):
        if self.targets not in TARGETS:
            raise ValueError(f"targets={self.targets!r} is not one of {TARGETS}")
        if self.size not in DETECTOR_SIZES:
            raise ValueError(f"size={self.size!r} is not one of {sorted(DETECTOR_SIZES)}")
        if set(self.train_phantoms) & set(self.val_phantoms):
            raise ValueError(f"train_phantoms {self.train_phantoms} and val_phantoms {self.val_phantoms} overlap: "
                             "validation must use unseen phantom variants")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"lr={self.lr!r} must be a positive finite number")
        for name in ("frames_per_phantom", "epochs", "batch_size"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"{name}={getattr(self, name)!r} must be a positive integer")


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve: P(score of a positive > score of a negative), ties counting half."""
    scores, labels = np.asarray(scores, dtype=float), np.asarray(labels, dtype=bool)
    pos, neg = scores[labels], scores[~labels]
    if pos.size == 0 or neg.size == 0:
        raise ValueError(f"AUROC needs both classes: {pos.size} positives, {neg.size} negatives")
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    ranks = np.empty(order.size)
    values = np.concatenate([pos, neg])[order]
    # average ranks over ties
    i = 0
    while i < values.size:
        j = i
        while j + 1 < values.size and values[j + 1] == values[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return float((ranks[:pos.size].sum() - pos.size * (pos.size + 1) / 2) / (pos.size * neg.size))


def pixel_pitch_mm(image_shape: tuple[int, int]) -> tuple[float, float]:
    """(row, col) pixel pitch in mm of a B-mode image of ``image_shape``."""
    h, w = image_shape
    return IMAGING_DEPTH_M * 1e3 / (h - 1), APERTURE_M * 1e3 / (w - 1)


def evaluate(model: torch.nn.Module, data: dict, batch_size: int = 64) -> dict:
    """AUROCs, confidence gaps and localization error (mm) of ``model`` on ``data`` (module docstring)."""
    confidence, points = predict(model, data["images"].astype(np.float32) / 255.0, batch_size=batch_size)
    present = data["present"]
    absent = ~data["in_view"] | (data["force"] <= 0)
    row_mm, col_mm = pixel_pitch_mm(data["images"].shape[1:])
    err = np.hypot((points[present, 0] - data["pixel"][present, 0]) * row_mm,
                   (points[present, 1] - data["pixel"][present, 1]) * col_mm)
    in_view = data["in_view"] & (data["force"] > 0)
    visible = data["visible"]

    def versus_absent(positive: np.ndarray) -> float:
        both = positive | absent
        return auroc(confidence[both], positive[both])

    return {"auroc": versus_absent(visible), "auroc_all": auroc(confidence, visible),
            "auroc_present": versus_absent(present),
            "visibility_mae": float(np.abs(confidence[in_view] - data["visibility"][in_view]).mean()),
            "confidence_absent_p95": float(np.percentile(confidence[absent], 95)),
            "median_error_mm": float(np.median(err)),
            "p90_error_mm": float(np.percentile(err, 90)), "frames": int(present.size),
            "present": int(present.sum()), "confidence_present": float(confidence[present].mean()),
            "confidence_absent": float(confidence[~present].mean())}


def _batches(n: int, batch_size: int, rng: np.random.Generator):
    order = rng.permutation(n)
    for i in range(0, n, batch_size):
        yield order[i:i + batch_size]


def initial_detector(cfg: DetectorTrainConfig) -> torch.nn.Module:
    """The network a run starts from: fresh weights of ``cfg.size``, or ``cfg.init_from``'s (in training mode).

    Raises ``FileNotFoundError``/``ValueError`` (``load_detector``'s) for a missing or bad checkpoint, and
    ``ValueError`` when its size is not ``cfg.size``.

    >>> initial_detector(DetectorTrainConfig(size="small")).training
    True
    """
    if cfg.init_from is None:
        return make_detector(cfg.size)
    model, _ = load_detector(cfg.init_from)
    expected = make_detector(cfg.size).size_args
    if model.size_args != expected:
        raise ValueError(f"init_from={cfg.init_from!r} is a detector of size_args {model.size_args}, not of "
                         f"size={cfg.size!r} ({expected})")
    return model.train()


def train_detector(cfg: DetectorTrainConfig, out: Path, progress: bool = True) -> dict:
    """Render the data, train, validate every epoch, write checkpoints and metrics into ``out``."""
    from tqdm import tqdm

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"--out {out} is not empty; choose a new directory (nothing is overwritten)")
    model = initial_detector(cfg)  # before the folder: a bad checkpoint leaves nothing behind
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    data_cfg = DatasetConfig(frames_per_phantom=cfg.frames_per_phantom)
    train = generate(cfg.train_phantoms, data_cfg, seed=cfg.seed, progress=progress)
    val = generate(cfg.val_phantoms, data_cfg, seed=cfg.seed + 1, progress=progress)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = cfg.epochs * math.ceil(len(train["images"]) / cfg.batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=cfg.lr, total_steps=steps, pct_start=0.15)
    images = torch.from_numpy(train["images"]).unsqueeze(1)
    pixels = torch.from_numpy(np.nan_to_num(train["pixel"], nan=0.0))
    graded = cfg.targets != "binary"
    labelled = torch.from_numpy(train["in_view"] if graded else train["present"])
    amplitude = torch.from_numpy(train[cfg.targets] if graded else train["present"].astype(np.float32))
    loss_fn = quality_focal_loss if graded else heatmap_loss
    rng = np.random.default_rng(cfg.seed)
    meta = {"config": asdict(cfg), "dataset": asdict(data_cfg)}
    best, history = None, []
    start = time.perf_counter()
    bar = tqdm(total=steps, desc=f"detector {cfg.size}", unit="batch", disable=not progress)
    for epoch in range(cfg.epochs):
        model.train()
        losses = []
        for idx in _batches(len(images), cfg.batch_size, rng):
            idx = torch.from_numpy(idx)
            x = images[idx].float() / 255.0
            logits = model(x)
            target = gaussian_heatmap_targets(pixels[idx], labelled[idx], tuple(logits.shape[-2:]))
            loss = loss_fn(logits, target * amplitude[idx].view(-1, 1, 1, 1))
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite detector loss at epoch {epoch}: lower lr={cfg.lr}")
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            schedule.step()
            losses.append(loss.item())
            bar.update()
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.3f}")
        metrics = {"epoch": epoch, "train_loss": float(np.mean(losses)), **evaluate(model, val),
                   "wall_time_s": round(time.perf_counter() - start, 1)}
        history.append(metrics)
        save_checkpoint(out / "checkpoint_last.pt", model, {**meta, "metrics": metrics})
        key = (metrics["auroc"], -metrics["median_error_mm"])
        if best is None or key > best[0]:
            best = (key, metrics)
            save_checkpoint(out / "checkpoint_best.pt", model, {**meta, "metrics": metrics}, half=True)
        with open(out / "metrics.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(history[0]))
            writer.writeheader()
            writer.writerows(history)
    bar.close()
    summary = {"config": asdict(cfg), "best": best[1], "last": history[-1],
               "train_frames": int(len(train["images"])), "val_frames": int(len(val["images"])),
               "train_present": float(train["present"].mean()), "val_present": float(val["present"].mean())}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


__all__ = ["DetectorTrainConfig", "auroc", "evaluate", "initial_detector", "pixel_pitch_mm", "train_detector"]
