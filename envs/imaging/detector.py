"""The learned spinous-process detector of the paper (Sec. VI-A): a ResNet18 heatmap network, in plain torch.

The paper detects the spinous process with "ResNet18 as its backbone followed by three deconvolutional
layers and one convolutional layer. The output of the network is a heatmap, composed of the probability
of each pixel being a spinous process. The point with the maximum probability is then identified as the
spinous process." Its confidence ``P_c`` is that maximum probability. The topology is the "Simple
Baselines" heatmap head (Xiao et al., ECCV 2018) on a ResNet18 (He et al., CVPR 2016):

- ``SpineDetector(width)``: ResNet18 (stem conv 7x7/2 + BN + ReLU + max-pool 3x3/2, four stages of two
  BasicBlocks with ``width, 2w, 4w, 8w`` channels and strides ``1, 2, 2, 2``), three
  ``ConvTranspose2d(k=4, s=2, p=1)`` + BN + ReLU layers and a 1x1 conv to one channel of heatmap
  **logits**. Input ``(N, 1, H, W)`` in ``[0, 1]`` (``H, W`` multiples of 32), output
  ``(N, 1, H/4, W/4)`` (``HEATMAP_STRIDE``). ``width=64`` is the paper's ResNet18 (~15.4 M parameters),
  ``width=16`` a small one (~1.0 M); presets in ``DETECTOR_SIZES`` / ``make_detector``.
- ``gaussian_heatmap_targets`` and ``heatmap_loss``: CenterNet's training targets and penalty-reduced
  pixel-wise focal loss (Zhou et al., "Objects as Points", 2019).
- ``decode``: ``P_c = sigmoid(max logit)`` and the point, the argmax cell refined by a 3x3 soft-argmax
  of the probabilities, in image pixels ``(row, col)`` (the convention of ``BModeImage.sp_pixel``).
- ``predict``: batched, no-grad inference on numpy or torch images; ``save_checkpoint`` /
  ``load_detector``: a versioned, ``weights_only``-loadable checkpoint (optionally float16 on disk).

Pixel convention: pixel ``i`` of an image has its centre at coordinate ``i``; heatmap cell ``k`` covers
image pixels ``[k * stride, (k + 1) * stride)``, so ``heat = (pix + 0.5) / stride - 0.5`` and back
``pix = (heat + 0.5) * stride - 0.5``.

Examples:
    >>> import torch
    >>> net = make_detector("small")
    >>> logits = net.eval()(torch.zeros(2, 1, 128, 128))
    >>> tuple(logits.shape)
    (2, 1, 32, 32)
    >>> round(sum(p.numel() for p in net.parameters()) / 1e6, 2)  # million parameters
    0.96
    >>> confidence, points = decode(logits)
    >>> tuple(confidence.shape), tuple(points.shape)
    ((2,), (2, 2))
    >>> bool((confidence < 0.1).all())  # the negative bias prior: an untrained net is unconfident
    True
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the torch convention)

__all__ = [
    "CHECKPOINT_FORMAT",
    "DETECTOR_SIZES",
    "FOCAL_ALPHA",
    "FOCAL_BETA",
    "HEATMAP_PRIOR_BIAS",
    "HEATMAP_SIGMA",
    "HEATMAP_STRIDE",
    "INPUT_MULTIPLE",
    "SpineDetector",
    "check_image",
    "decode",
    "fold_batchnorm",
    "gaussian_heatmap_targets",
    "heatmap_loss",
    "load_detector",
    "make_detector",
    "peak",
    "predict",
    "save_checkpoint",
]

HEATMAP_STRIDE = 4
"""Image pixels per heatmap cell: ResNet18 downsamples by 32 (stem /4, three stride-2 stages), the three
stride-2 deconvolutions upsample by 8 (Xiao et al. 2018: output at 1/4 of the input)."""
INPUT_MULTIPLE = 32
"""``H`` and ``W`` must be multiples of ResNet18's total downsampling, 32 (stem /4 and stages /8), so that
the deconvolutions return exactly ``H / 4 x W / 4``."""
HEATMAP_SIGMA = 1.0
"""Gaussian target sigma, in heatmap cells (assumption/model choice: the tip echo spans ~2 mm, about one
heatmap cell: 4 image px of 0.47 mm at 128 rows over 60 mm)."""
FOCAL_ALPHA = 2.0
"""Focal exponent on the predicted probability (Zhou et al. 2019, "Objects as Points", eq. 1: alpha = 2)."""
FOCAL_BETA = 4.0
"""Penalty-reduction exponent on ``1 - target`` near a peak (Zhou et al. 2019, eq. 1: beta = 4)."""
HEATMAP_PRIOR_BIAS = -4.0
"""Initial bias of the final 1x1 conv, a logit (assumption/model choice, after the focal-loss prior of
Lin et al. 2017 and CenterNet: prior 0.1 -> -2.19 in CenterNet, 0.01 -> -4.6 in RetinaNet; -4.0 gives
sigmoid 0.018, so an untrained detector's confidence ``P_c`` starts low)."""
DEFAULT_DECONV_CHANNELS = 256
"""Deconvolution channels of the paper-size head (Xiao et al. 2018: three 256-channel deconvolutions);
other widths use ``4 * width`` (256 at width 64, so the head scales with the backbone)."""
PAPER_WIDTH = 64
"""Stem channels of the standard ResNet18 (He et al. 2016, Table 1: conv1 64, then 64-128-256-512)."""
DETECTOR_SIZES: dict[str, dict[str, int]] = {"paper": dict(width=PAPER_WIDTH), "small": dict(width=16)}
"""Named presets for ``make_detector``: the paper's ResNet18 (~15.4 M parameters) and a 1/4-width one
(~1.0 M parameters, ~16x fewer FLOPs) for CPU training and fast scoring."""
CHECKPOINT_FORMAT = "capo_rl.spine_detector/1"
"""The ``format`` tag written by ``save_checkpoint`` and required by ``load_detector``."""
PREDICT_BATCH_SIZE = 64
"""Default inference batch of ``predict`` (assumption/model choice: bounds memory at ~64 x 128 x 128
images per forward pass)."""
_STAGE_STRIDES = (1, 2, 2, 2)
"""ResNet18's four stages (He et al. 2016, Table 1: conv2_x..conv5_x; conv2_x follows the max-pool)."""
_BLOCKS_PER_STAGE = 2
"""ResNet18: two BasicBlocks per stage (He et al. 2016, Table 1, the 18-layer column)."""


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


class _BasicBlock(nn.Module):
    """ResNet's BasicBlock: two 3x3 conv + BN, ReLU, identity or 1x1-stride-2 (+ BN) shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, stride=1, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_ch)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_ch != out_ch:
            self.downsample = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), nn.BatchNorm2d(out_ch))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        shortcut = x if self.downsample is None else self.downsample(x)
        return F.relu(out + shortcut, inplace=True)


class SpineDetector(nn.Module):
    """ResNet18 backbone + three deconvolutions + a 1x1 conv: one channel of spinous-process heatmap logits.

    Args:
        width: stem channels; the stages have ``width, 2 width, 4 width, 8 width`` (64 = ResNet18).
        deconv_channels: channels of the three deconvolutions (default 256 at width 64, else ``4 * width``).
        in_channels: image channels (1 for B-mode).

    ``forward`` takes ``(N, in_channels, H, W)`` floats in ``[0, 1]`` with ``H, W`` multiples of 32 and
    returns logits ``(N, 1, H / 4, W / 4)``; ``torch.sigmoid`` of them is the per-cell probability.

    Examples:
        >>> import torch
        >>> net = SpineDetector(width=8)
        >>> net.size_args
        {'width': 8, 'deconv_channels': 32, 'in_channels': 1}
        >>> tuple(net(torch.rand(3, 1, 64, 96)).shape)
        (3, 1, 16, 24)
    """

    def __init__(self, width: int = PAPER_WIDTH, deconv_channels: int | None = None, in_channels: int = 1) -> None:
        super().__init__()
        width = _positive_int("width", width)
        in_channels = _positive_int("in_channels", in_channels)
        if deconv_channels is None:
            deconv_channels = DEFAULT_DECONV_CHANNELS if width == PAPER_WIDTH else 4 * width
        deconv_channels = _positive_int("deconv_channels", deconv_channels)
        self.size_args: dict[str, int] = {"width": width, "deconv_channels": deconv_channels, "in_channels": in_channels}

        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, width, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        stages, ch = [], width
        for i, stride in enumerate(_STAGE_STRIDES):
            out_ch = width * 2**i
            blocks = [_BasicBlock(ch, out_ch, stride)] + [_BasicBlock(out_ch, out_ch, 1) for _ in range(_BLOCKS_PER_STAGE - 1)]
            stages.append(nn.Sequential(*blocks))
            ch = out_ch
        self.stages = nn.Sequential(*stages)
        deconvs = []
        for _ in range(3):
            deconvs += [
                nn.ConvTranspose2d(ch, deconv_channels, 4, stride=2, padding=1, bias=False),
                nn.BatchNorm2d(deconv_channels),
                nn.ReLU(inplace=True),
            ]
            ch = deconv_channels
        self.deconvs = nn.Sequential(*deconvs)
        self.head = nn.Conv2d(ch, 1, 1)
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")  # torchvision's ResNet init
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.head.weight, std=0.001)  # Xiao et al. 2018's head init
        nn.init.constant_(self.head.bias, HEATMAP_PRIOR_BIAS)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Heatmap logits ``(N, 1, H / 4, W / 4)`` of images ``(N, in_channels, H, W)``."""
        check_image(image, self.size_args["in_channels"])
        return self.head(self.deconvs(self.stages(self.stem(image))))


def check_image(image: torch.Tensor, in_channels: int) -> None:
    """ValueError unless ``image`` is a floating ``(N, in_channels, H, W)`` batch with ``H, W`` multiples of 32.

    Examples:
        >>> check_image(torch.zeros(1, 1, 64, 32), 1)
        >>> check_image(torch.zeros(1, 3, 64, 32), 1)
        Traceback (most recent call last):
        ...
        ValueError: image must have shape (N, 1, H, W), got (1, 3, 64, 32)
    """
    if image.ndim != 4 or image.shape[1] != in_channels:
        raise ValueError(f"image must have shape (N, {in_channels}, H, W), got {tuple(image.shape)}")
    H, W = image.shape[-2:]
    if H % INPUT_MULTIPLE or W % INPUT_MULTIPLE or H == 0 or W == 0:
        raise ValueError(f"image height and width must be positive multiples of {INPUT_MULTIPLE}, got {H}x{W}")
    if not image.is_floating_point():
        raise ValueError(f"image must be a floating tensor in [0, 1], got dtype {image.dtype}")


def make_detector(size: str) -> SpineDetector:
    """A fresh ``SpineDetector`` of a named size (``DETECTOR_SIZES``: ``"paper"`` or ``"small"``).

    Examples:
        >>> make_detector("paper").size_args["width"]
        64
        >>> make_detector("huge")
        Traceback (most recent call last):
        ...
        ValueError: unknown detector size 'huge'; allowed: 'paper', 'small'
    """
    if size not in DETECTOR_SIZES:
        raise ValueError(f"unknown detector size {size!r}; allowed: {', '.join(repr(k) for k in DETECTOR_SIZES)}")
    return SpineDetector(**DETECTOR_SIZES[size])


def _pix_to_heat(pix: torch.Tensor, stride: int) -> torch.Tensor:
    return (pix + 0.5) / stride - 0.5


def _heat_to_pix(heat: torch.Tensor, stride: int) -> torch.Tensor:
    return (heat + 0.5) * stride - 0.5


def gaussian_heatmap_targets(
    pixels: torch.Tensor,
    present: torch.Tensor,
    heatmap_shape: tuple[int, int],
    sigma: float = HEATMAP_SIGMA,
    stride: int = HEATMAP_STRIDE,
) -> torch.Tensor:
    """CenterNet-style targets ``(N, 1, h, w)``: a Gaussian of height 1 at each present label, zeros elsewhere.

    ``pixels`` ``(N, 2)`` are the labels' ``(row, col)`` in image pixels; ``present`` ``(N,)`` says which
    frames have one (absent rows of ``pixels`` are ignored, NaN allowed). The Gaussian (``sigma`` in
    heatmap cells) is centred at the label's sub-cell heatmap position ``(pix + 0.5) / stride - 0.5``; the
    nearest cell is set to exactly 1, the one positive of ``heatmap_loss``. A present label must lie on
    the image, i.e. within the heatmap's cells.

    Examples:
        >>> import torch
        >>> t = gaussian_heatmap_targets(torch.tensor([[9.5, 2.0], [0.0, 0.0]]), torch.tensor([True, False]), (8, 8))
        >>> tuple(t.shape), float(t[0, 0, 2, 0]), float(t[1].sum())  # image pixel (9.5, 2) -> cell (2, 0)
        ((2, 1, 8, 8), 1.0, 0.0)
        >>> round(float(t[0, 0, 2, 1]), 3)  # one cell to the right: exp(-(1 - 0.125)^2 / 2), the label at col 0.125
        0.682
    """
    pixels = torch.as_tensor(pixels)
    present = torch.as_tensor(present)
    if pixels.ndim != 2 or pixels.shape[1] != 2:
        raise ValueError(f"pixels must have shape (N, 2) of (row, col), got {tuple(pixels.shape)}")
    if present.shape != pixels.shape[:1] or present.dtype != torch.bool:
        n = pixels.shape[0]
        raise ValueError(f"present must be a bool tensor of shape ({n},), got {present.dtype} {tuple(present.shape)}")
    h, w = (int(v) for v in heatmap_shape)
    if h < 1 or w < 1:
        raise ValueError(f"heatmap_shape must be two positive ints, got {heatmap_shape!r}")
    if not (math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a positive finite number of heatmap cells, got {sigma!r}")
    stride = _positive_int("stride", stride)

    dtype = pixels.dtype if pixels.is_floating_point() else torch.float32
    heat = _pix_to_heat(pixels.to(dtype), stride)
    heat = torch.where(present[:, None], heat, torch.zeros_like(heat))  # absent rows: any value, even NaN
    upper = torch.tensor([h, w], dtype=dtype) - 0.5
    outside = present & ~((heat >= -0.5) & (heat <= upper)).all(dim=1)
    if outside.any():
        i = int(outside.nonzero()[0])
        raise ValueError(f"label {i} at image pixel {pixels[i].tolist()} lies outside the {h * stride}x{w * stride} image")

    rows = torch.arange(h, dtype=dtype)
    cols = torch.arange(w, dtype=dtype)
    gy = torch.exp(-((rows[None, :] - heat[:, :1]) ** 2) / (2 * sigma**2))  # (N, h)
    gx = torch.exp(-((cols[None, :] - heat[:, 1:]) ** 2) / (2 * sigma**2))  # (N, w)
    targets = gy[:, :, None] * gx[:, None, :]
    peak = heat.round().long()
    peak[:, 0].clamp_(0, h - 1)
    peak[:, 1].clamp_(0, w - 1)
    n = torch.arange(pixels.shape[0])
    targets[n, peak[:, 0], peak[:, 1]] = 1.0
    targets = targets * present[:, None, None].to(dtype)
    return targets[:, None]


def _loss_inputs(logits: torch.Tensor, targets: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Both heatmap losses' inputs: same shape, float logits, targets in their dtype."""
    if logits.shape != targets.shape:
        raise ValueError(f"logits and targets must have the same shape, got {tuple(logits.shape)} and {tuple(targets.shape)}")
    logits = logits.float()
    return logits, targets.to(logits.dtype)


def heatmap_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced pixel-wise focal loss (alpha 2, beta 4), per present frame.

    ``-1 / max(1, P) sum_cells { (1 - p)^a log p  if y = 1;  (1 - y)^b p^a log(1 - p)  otherwise }`` with
    ``p = sigmoid(logits)``, ``y = targets`` and ``P`` the number of positive cells (one per present
    frame of ``gaussian_heatmap_targets``). Log-probabilities come from ``logsigmoid``, so any finite
    logits give a finite loss.

    Examples:
        >>> import torch
        >>> y = gaussian_heatmap_targets(torch.tensor([[16.0, 16.0]]), torch.tensor([True]), (8, 8))
        >>> good, bad = torch.where(y > 0.5, 5.0, -5.0), torch.zeros_like(y)
        >>> bool(heatmap_loss(good, y) < heatmap_loss(bad, y))
        True
    """
    logits, targets = _loss_inputs(logits, targets)
    pos = targets == 1.0
    log_p = F.logsigmoid(logits)
    log_1mp = F.logsigmoid(-logits)
    p, one_minus_p = torch.sigmoid(logits), torch.sigmoid(-logits)
    pos_term = one_minus_p.pow(FOCAL_ALPHA) * log_p
    neg_term = (1.0 - targets).pow(FOCAL_BETA) * p.pow(FOCAL_ALPHA) * log_1mp
    total = torch.where(pos, pos_term, neg_term).sum()
    return -total / pos.sum().clamp(min=1)


QUALITY_FOCAL_BETA = 2.0
"""Modulation exponent of the quality focal loss (Li et al., Generalized Focal Loss, NeurIPS 2020: beta 2)."""


def quality_focal_loss(logits: torch.Tensor, targets: torch.Tensor, beta: float = QUALITY_FOCAL_BETA) -> torch.Tensor:
    """Quality focal loss for *graded* heatmap targets in [0, 1], per labelled frame.

    ``-1 / max(1, P) sum_cells |y - p|^beta (y log p + (1 - y) log(1 - p))`` with ``p = sigmoid(logits)``
    and ``P`` the number of frames whose target has a peak. Unlike ``heatmap_loss`` it needs no cell at
    exactly 1: a peak of height ``q`` teaches the network to answer ``q``, so its confidence can track
    how clearly a process shows (Li et al. 2020, for detection quality scores).

    Examples:
        >>> import torch
        >>> y = 0.6 * gaussian_heatmap_targets(torch.tensor([[16.0, 16.0]]), torch.tensor([True]), (8, 8))
        >>> right, over = torch.logit(y.clamp(1e-4, 1 - 1e-4)), torch.logit((y * 1.6).clamp(1e-4, 1 - 1e-4))
        >>> bool(quality_focal_loss(right, y) < quality_focal_loss(over, y))
        True
    """
    logits, targets = _loss_inputs(logits, targets)
    p = torch.sigmoid(logits)
    bce = -(targets * F.logsigmoid(logits) + (1.0 - targets) * F.logsigmoid(-logits))
    total = ((targets - p).abs().pow(beta) * bce).sum()
    frames = (targets.flatten(1).amax(dim=1) > 0).sum()
    return total / frames.clamp(min=1)


def peak(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``P_c = sigmoid(max logit)`` ``(N,)`` and the flat index of that cell ``(N,)`` of logits ``(N, 1, h, w)``.

    Examples:
        >>> import torch
        >>> logits = torch.full((1, 1, 8, 8), -6.0)
        >>> logits[0, 0, 2, 5] = 3.0
        >>> conf, idx = peak(logits)
        >>> round(float(conf[0]), 4), int(idx[0])  # row 2, column 5 of 8
        (0.9526, 21)
    """
    max_logit, idx = logits.detach().float().reshape(logits.shape[0], -1).max(dim=1)
    return torch.sigmoid(max_logit), idx


def decode(logits: torch.Tensor, stride: int = HEATMAP_STRIDE) -> tuple[torch.Tensor, torch.Tensor]:
    """Confidence ``P_c`` ``(N,)`` and located point ``(N, 2)`` (image ``(row, col)``) of logits ``(N, 1, h, w)``.

    ``P_c = sigmoid(max logit)``. The point is the argmax cell shifted by the probability-weighted mean
    offset over its 3x3 neighbourhood (cells beyond the border weigh 0), mapped to image pixels with
    ``pix = (heat + 0.5) * stride - 0.5``. The soft-argmax pulls a broad peak towards its argmax cell: on
    a Gaussian blob of probability with sigma 0.5 cells the error is < 0.1 image px, with sigma 1 cell up
    to ~0.9 px (at stride 4) for a label half a cell off.

    Examples:
        >>> import torch
        >>> logits = torch.full((1, 1, 8, 8), -6.0)
        >>> logits[0, 0, 2, 5] = 3.0
        >>> conf, pts = decode(logits)
        >>> round(float(conf[0]), 4), pts[0].tolist()  # cell (2, 5) -> image pixel ((2 + 0.5) * 4 - 0.5, ...)
        (0.9526, [9.5, 21.5])
    """
    if logits.ndim != 4 or logits.shape[1] != 1 or logits.shape[0] < 1:
        raise ValueError(f"logits must have shape (N, 1, h, w) with N >= 1, got {tuple(logits.shape)}")
    stride = _positive_int("stride", stride)
    logits = logits.detach().float()
    N, _, h, w = logits.shape
    confidence, idx = peak(logits)
    r, c = idx // w, idx % w
    prob = F.pad(torch.sigmoid(logits[:, 0]), (1, 1, 1, 1))  # zero weight outside the map
    k = torch.arange(3)
    win = prob[torch.arange(N)[:, None, None], (r[:, None] + k)[:, :, None], (c[:, None] + k)[:, None, :]]  # (N, 3, 3)
    off = (k - 1).to(win.dtype)
    total = win.sum(dim=(1, 2))
    d_row = (win.sum(dim=2) * off).sum(dim=1) / total
    d_col = (win.sum(dim=1) * off).sum(dim=1) / total
    heat = torch.stack([r + d_row, c + d_col], dim=1)
    return confidence, _heat_to_pix(heat, stride)


@torch.no_grad()
def predict(
    model: SpineDetector, images: np.ndarray | torch.Tensor, batch_size: int = PREDICT_BATCH_SIZE
) -> tuple[np.ndarray, np.ndarray]:
    """Confidence ``(N,)`` and points ``(N, 2)`` (image ``(row, col)``) for images ``(N, H, W)`` or ``(N, 1, H, W)``.

    Runs ``model`` in eval mode (its previous mode is restored), ``batch_size`` images at a time, on
    the model's device; returns float32 numpy arrays.

    Examples:
        >>> import numpy as np
        >>> conf, pts = predict(SpineDetector(width=8), np.zeros((3, 64, 64), np.float32), batch_size=2)
        >>> conf.shape, pts.shape, conf.dtype
        ((3,), (3, 2), dtype('float32'))
    """
    batch_size = _positive_int("batch_size", batch_size)
    x = torch.as_tensor(np.asarray(images) if not isinstance(images, torch.Tensor) else images)
    if x.ndim == 3:
        x = x[:, None]
    if x.ndim != 4 or x.shape[0] < 1:
        raise ValueError(f"images must have shape (N, H, W) or (N, 1, H, W) with N >= 1, got {tuple(x.shape)}")
    param = next(itertools.chain(model.parameters(), model.buffers()))  # the fast path holds buffers only
    was_training = model.training
    model.eval()
    try:
        confs, points = [], []
        for start in range(0, x.shape[0], batch_size):
            batch = x[start : start + batch_size].to(device=param.device, dtype=param.dtype)
            conf, pts = decode(model(batch))
            confs.append(conf.cpu())
            points.append(pts.cpu())
    finally:
        model.train(was_training)
    return torch.cat(confs).numpy().astype(np.float32), torch.cat(points).numpy().astype(np.float32)


def _fold(conv: nn.Module, bn: nn.BatchNorm2d) -> None:
    """Fold eval-mode ``bn`` into ``conv`` in place: ``bn(conv(x)) == conv'(x)`` (a ConvTranspose2d's output
    channels are its weight's dim 1)."""
    scale = bn.weight.detach() / torch.sqrt(bn.running_var + bn.eps)
    shape = (1, -1, 1, 1) if isinstance(conv, nn.ConvTranspose2d) else (-1, 1, 1, 1)
    bias = conv.bias.detach() if conv.bias is not None else torch.zeros_like(bn.running_mean)
    conv.weight = nn.Parameter(conv.weight.detach() * scale.reshape(shape))
    conv.bias = nn.Parameter((bias - bn.running_mean) * scale + bn.bias.detach())


def fold_batchnorm(model: SpineDetector) -> SpineDetector:
    """An inference copy of ``model`` with every BatchNorm folded into the convolution before it (eval mode).

    The same function (outputs agree to float rounding, ~1e-6) with 20 fewer layers per forward pass; the
    original is untouched.

    Examples:
        >>> import torch
        >>> net = SpineDetector(width=8).eval()
        >>> x = torch.rand(2, 1, 64, 64)
        >>> bool(torch.allclose(fold_batchnorm(net)(x), net(x), atol=1e-5))
        True
    """
    import copy

    folded = copy.deepcopy(model).eval()
    _fold(folded.stem[0], folded.stem[1])
    folded.stem[1] = nn.Identity()
    for stage in folded.stages:
        for block in stage:
            _fold(block.conv1, block.bn1)
            _fold(block.conv2, block.bn2)
            block.bn1, block.bn2 = nn.Identity(), nn.Identity()
            if block.downsample is not None:
                _fold(block.downsample[0], block.downsample[1])
                block.downsample[1] = nn.Identity()
    for i, layer in enumerate(folded.deconvs):
        if isinstance(layer, nn.BatchNorm2d):
            _fold(folded.deconvs[i - 1], layer)
            folded.deconvs[i] = nn.Identity()
    return folded


_PLAIN_SCALARS = (str, int, float, bool, type(None))
"""Value types that ``torch.load(weights_only=True)`` reads back (besides tensors, dicts, lists and tuples)."""


def _plain(value: Any, where: str) -> Any:
    """``value`` with numpy scalars/arrays turned into Python values; ValueError naming any other type."""
    if isinstance(value, (*_PLAIN_SCALARS, torch.Tensor)):
        return value
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    if isinstance(value, dict):
        return {k: _plain(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v, f"{where}[{i}]") for i, v in enumerate(value))
    raise ValueError(f"{where} is a {type(value).__name__}; checkpoint meta allows str, numbers, bool, None, "
                     "lists, tuples, dicts, tensors and numpy values")


def save_checkpoint(path: str | Path, model: SpineDetector, meta: dict, half: bool = False) -> None:
    """Write ``{"format", "size_args", "state_dict", "meta"}`` with ``torch.save`` (weights float16 if ``half``).

    ``meta`` may hold str, numbers, bool, None, lists, tuples, dicts and tensors (numpy scalars and arrays
    are stored as Python values), so that ``load_detector`` reads it with ``weights_only=True``.
    ``half`` halves the file; ``load_detector`` restores float32.

    Examples:
        >>> import tempfile, os
        >>> net = SpineDetector(width=8)
        >>> with tempfile.TemporaryDirectory() as d:
        ...     save_checkpoint(os.path.join(d, "det.pt"), net, {"steps": 0}, half=True)
        ...     loaded, meta = load_detector(os.path.join(d, "det.pt"))
        >>> loaded.size_args == net.size_args, meta
        (True, {'steps': 0})
    """
    if not isinstance(meta, dict):
        raise ValueError(f"meta must be a dict, got {type(meta).__name__}")
    meta = _plain(meta, "meta")
    state = {}
    for key, value in model.state_dict().items():
        value = value.detach().cpu()
        state[key] = value.half() if half and value.is_floating_point() else value.clone()
    torch.save({"format": CHECKPOINT_FORMAT, "size_args": dict(model.size_args), "state_dict": state, "meta": meta}, Path(path))


def load_detector(path: str | Path) -> tuple[SpineDetector, dict]:
    """A ``SpineDetector`` (float32, eval mode, CPU) and its ``meta`` from a ``save_checkpoint`` file.

    Raises ``FileNotFoundError`` if ``path`` is missing, ``ValueError`` if it is not a checkpoint of format
    ``CHECKPOINT_FORMAT`` or its state dict does not fit its declared size.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"detector checkpoint {str(path)!r} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # an unreadable / non-torch file: report it as a bad checkpoint
        first_line = (str(err).strip().splitlines() or [""])[0][:200]
        raise ValueError(f"{str(path)!r} is not a torch checkpoint ({type(err).__name__}: {first_line})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = f"format {ckpt.get('format')!r}, keys {sorted(map(str, ckpt))}" if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(f"{str(path)!r} is not a {CHECKPOINT_FORMAT!r} checkpoint; found {found}")
    size_args, state, meta = ckpt.get("size_args"), ckpt.get("state_dict"), ckpt.get("meta", {})
    if not isinstance(size_args, dict) or not isinstance(state, dict):
        raise ValueError(f"{str(path)!r}: 'size_args' and 'state_dict' must be dicts, got {type(size_args).__name__} "
                         f"and {type(state).__name__}")
    try:
        model = SpineDetector(**size_args)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{str(path)!r}: bad size_args {size_args!r} ({err})") from None
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    misshaped = [k for k in expected
                 if k in state and (not isinstance(state[k], torch.Tensor) or state[k].shape != expected[k].shape)]
    if missing or unexpected or misshaped:
        if missing:
            what = f"missing key {missing[0]!r}"
        elif unexpected:
            what = f"unexpected key {unexpected[0]!r}"
        else:
            k = misshaped[0]
            got = tuple(state[k].shape) if isinstance(state[k], torch.Tensor) else type(state[k]).__name__
            what = f"key {k!r} has shape {got}, expected {tuple(expected[k].shape)}"
        raise ValueError(f"{str(path)!r}: state_dict does not match size {size_args!r}: {what} "
                         f"({len(missing)} missing, {len(unexpected)} unexpected, {len(misshaped)} mis-shaped)")
    model.load_state_dict({k: v.to(expected[k].dtype) for k, v in state.items()})
    return model.eval(), meta
