"""The three training losses: depth maps (L_DM, with the wrist mask), penetration (L_P)
and Laplacian smoothness (L_L); ``L = L_P + L_DM + 5 L_L`` (:func:`total_loss`).

Plain functions on batched tensors; dtype and device follow the inputs.

- :func:`wrist_mask` (paper, section 4.1): the ground-truth pixels that the prediction has
  no counterpart for and that form blobs at least ``kernel x kernel`` wide (the forearm
  and the wrist of a scan), found by a morphological opening of ``GT \\ (GT & pred)``.
- :func:`depth_loss`: smooth-L1 between rendered and (wrist-masked) ground-truth depth over
  the pixels where either is foreground (the paper), or only where both are (DeepHandMesh).
- :func:`penetration_loss`: DeepHandMesh's, rigid (spheres along non-adjacent bones) and
  non-rigid (fingertip bones against the skin of the palm and thumb base).
- :func:`laplacian_loss`: DeepHandMesh's uniform Laplacian ``|L x|^2`` with a sparse ``L``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from dhmlite.checks import check_shape
from dhmlite.errors import InputError

# --------------------------------------------------------------------------- wrist mask
MORPHOLOGY_ENGINES = ("maxpool", "kornia")


def binary_opening(mask: torch.Tensor, kernel: int = 13, engine: str = "maxpool") -> torch.Tensor:
    """Morphological opening of binary maps with a ``kernel x kernel`` square.

    Args:
        mask: ``(..., H, W)`` bool.
        kernel: odd side of the square structuring element.
        engine: ``"maxpool"`` (separable max pooling: erosion ``-max(-x)`` then dilation,
            each as a ``k x 1`` and a ``1 x k`` pass; exact for a flat square on binary
            maps) or ``"kornia"`` (``kornia.morphology.opening``, the reference). Both
            leave pixels outside the image out of the window (kornia's ``geodesic``).

    Returns:
        ``(..., H, W)`` bool, the opened maps.
    """
    if engine not in MORPHOLOGY_ENGINES:
        raise InputError(f"expected one of {MORPHOLOGY_ENGINES}, got {engine!r}", "engine")
    if kernel < 1 or kernel % 2 == 0:
        raise InputError(f"expected an odd kernel size >= 1, got {kernel}", "kernel")
    check_shape(mask, ("...", "H", "W"), "mask")
    shape = mask.shape
    x = mask.reshape(-1, 1, *shape[-2:]).float()
    r = kernel // 2
    if engine == "kornia":
        import kornia

        out = kornia.morphology.opening(x, torch.ones(kernel, kernel, device=x.device, dtype=x.dtype))
    else:

        def dilate(y):
            y = F.max_pool2d(y, (kernel, 1), stride=1, padding=(r, 0))
            return F.max_pool2d(y, (1, kernel), stride=1, padding=(0, r))

        out = dilate(-dilate(-x))
    return (out > 0.5).reshape(shape)


def wrist_mask(gt_mask: torch.Tensor, pred_mask: torch.Tensor, kernel: int = 13,
               engine: str = "maxpool") -> torch.Tensor:
    """The ground-truth pixels to leave out of the depth loss (paper, section 4.1).

    ``opening(GT - (GT & pred))``: the ground-truth foreground the prediction does not
    cover, less every part too thin for a ``kernel x kernel`` square (the silhouette's
    rim, the small misfits the loss must correct). What survives is the forearm and
    wrist of the scan, which the hand model has no counterpart for.

    Args:
        gt_mask, pred_mask: ``(..., H, W)`` bool foreground maps.

    Returns:
        ``(..., H, W)`` bool, True where the ground truth is masked out.
    """
    check_shape(pred_mask, tuple(gt_mask.shape), "pred_mask")
    return binary_opening(gt_mask & ~pred_mask, kernel, engine)


# --------------------------------------------------------------------------- L_DM
DEPTH_MASKS = ("either", "both")
REDUCTIONS = ("pixels", "masked", "none")


@dataclass(frozen=True)
class DepthLossSettings:
    """Settings of :func:`depth_loss`.

    Attributes:
        mask: ``"either"`` (default, the paper: pixels where the prediction or the masked
            ground truth is foreground) or ``"both"`` (DeepHandMesh: only where both are).
        wrist: apply :func:`wrist_mask` to the ground truth (default True).
        kernel: side of the wrist mask's opening (default 13, the paper's).
        engine: morphology engine of the opening (default ``"maxpool"``, tested identical
            to kornia's and faster, see bench/losses.py).
        beta: smooth-L1 transition, mm (default 1, torch's and DeepHandMesh's).
        reduction: ``"pixels"`` (default, DeepHandMesh's: the mean over all pixels of the
            masked per-pixel loss, the scale its loss weights were tuned for),
            ``"masked"`` (mean over the loss's pixels) or ``"none"`` (per sample, ``(B,)``,
            each the ``"pixels"`` mean of its own maps).
    """

    mask: str = "either"
    wrist: bool = True
    kernel: int = 13
    engine: str = "maxpool"
    beta: float = 1.0
    reduction: str = "pixels"

    def __post_init__(self):
        if self.mask not in DEPTH_MASKS:
            raise InputError(f"expected one of {DEPTH_MASKS}, got {self.mask!r}", "mask")
        if self.reduction not in REDUCTIONS:
            raise InputError(f"expected one of {REDUCTIONS}, got {self.reduction!r}", "reduction")
        if self.engine not in MORPHOLOGY_ENGINES:
            raise InputError(f"expected one of {MORPHOLOGY_ENGINES}, got {self.engine!r}", "engine")


def masked_ground_truth(pred_depth: torch.Tensor, gt_depth: torch.Tensor, kernel: int = 13,
                        engine: str = "maxpool") -> torch.Tensor:
    """``gt_depth`` with :func:`wrist_mask` pixels set to 0 (background); same shape."""
    drop = wrist_mask(gt_depth > 0, pred_depth.detach() > 0, kernel, engine)
    return gt_depth.masked_fill(drop, 0)


def depth_loss(pred_depth: torch.Tensor, gt_depth: torch.Tensor,
               settings: DepthLossSettings = DepthLossSettings()) -> torch.Tensor:
    """L_DM: smooth-L1 between rendered and ground-truth depth maps.

    Args:
        pred_depth: ``(B, N, H, W)`` mm, 0 = background, from
            :func:`dhmlite.render.render_depth` (antialiased pixels count as foreground:
            they carry the silhouette gradients).
        gt_depth: ``(B, N, H, W)`` mm, 0 = background (the view bank's).
        settings: :class:`DepthLossSettings`.

    Returns:
        A scalar (``(B,)`` for ``reduction="none"``), mm-scale.
    """
    check_shape(pred_depth, ("B", "N", "H", "W"), "pred_depth")
    check_shape(gt_depth, tuple(pred_depth.shape), "gt_depth")
    gt = gt_depth.to(pred_depth.dtype)
    if settings.wrist:
        gt = masked_ground_truth(pred_depth, gt, settings.kernel, settings.engine)
    pred_fg, gt_fg = pred_depth.detach() != 0, gt != 0
    mask = (pred_fg | gt_fg) if settings.mask == "either" else (pred_fg & gt_fg)
    per_pixel = F.smooth_l1_loss(pred_depth, gt, reduction="none", beta=settings.beta) * mask
    if settings.reduction == "none":
        return per_pixel.flatten(1).mean(1)
    if settings.reduction == "masked":
        return per_pixel.sum() / mask.sum().clamp_min(1)
    return per_pixel.mean()
