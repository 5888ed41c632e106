"""Mask clean-up: morphological opening and closing, and the removal of small connected blobs."""

from __future__ import annotations

import torch
from torch import Tensor

from limbtorch._check import check_count, check_shape

__all__ = ["clean_masks", "remove_small_blobs"]


def clean_masks(masks: Tensor, *, open_px: int = 0, close_px: int = 0, min_blob_px: int = 0) -> Tensor:
    """Clean up silhouettes (from ``foreground`` or elsewhere, e.g. OpenCV's subtractors), all off by default.

    Morphological opening then closing with square structuring elements of side ``2 r + 1``
    (``kornia.morphology``), then removal of 8-connected blobs of fewer than ``min_blob_px`` pixels.

    Args:
        masks: (B, V, H, W) bool.
        open_px: opening radius in pixels (removes specks and thin lines), 0 = off.
        close_px: closing radius in pixels (fills pinholes), 0 = off.
        min_blob_px: remove blobs smaller than this many pixels, 0 = off.

    Returns:
        (B, V, H, W) bool.
    """
    check_shape(masks, "B V H W", "masks")
    if masks.dtype != torch.bool:
        raise TypeError(f"masks: expected a bool tensor, got dtype {masks.dtype}")
    _check_cleanup(open_px, close_px, min_blob_px)
    if open_px or close_px:
        masks = _open_close(masks, open_px, close_px)
    if min_blob_px:
        masks = remove_small_blobs(masks, min_blob_px)
    return masks


def _check_cleanup(open_px: int, close_px: int, min_blob_px: int) -> None:
    for name, value in (("open_px", open_px), ("close_px", close_px), ("min_blob_px", min_blob_px)):
        check_count(value, name, 0)


def _open_close(masks: Tensor, open_px: int, close_px: int) -> Tensor:
    """Morphological opening then closing (square elements) of (B, V, H, W) bool masks with kornia."""
    from kornia.morphology import closing, opening

    b, v, h, w = masks.shape
    x = masks.reshape(b * v, 1, h, w).to(torch.float32)  # (B*V, 1, H, W)
    # Geodesic borders leave the pixels outside the image out of every window (OpenCV's default border for
    # morphology): neither operation then moves the silhouette at the image edge.
    if open_px:
        x = opening(x, x.new_ones(2 * open_px + 1, 2 * open_px + 1), border_type="geodesic")
    if close_px:
        x = closing(x, x.new_ones(2 * close_px + 1, 2 * close_px + 1), border_type="geodesic")
    return x.reshape(b, v, h, w) > 0.5


def remove_small_blobs(masks: Tensor, min_px: int, *, max_iters: int = 10_000) -> Tensor:
    """Remove 8-connected foreground blobs smaller than ``min_px`` pixels from every image at once.

    Connected components by label propagation: every horizontal run of foreground starts with one label (the
    index of its first pixel), then, until no label changes, each pixel takes the smallest label in its 3 x 3
    neighbourhood, labels jump to their label's label (pointer jumping), and each run takes its smallest label.
    Blob sizes by ``bincount``.

    Args:
        masks: (*, H, W) bool.
        min_px: blobs with fewer pixels are removed.
        max_iters: bound on the propagation iterations (reached only by pathological spirals).

    Returns:
        (*, H, W) bool.
    """
    check_shape(masks, "* H W", "masks")
    if masks.dtype != torch.bool:
        raise TypeError(f"masks: expected a bool tensor, got dtype {masks.dtype}")
    h, w = masks.shape[-2:]
    fg = masks.reshape(-1, 1, h, w)  # (I, 1, H, W)
    n = fg.numel()
    if n == 0:
        return masks.clone()
    ftype = torch.float32 if n < (1 << 24) else torch.float64  # labels must be exact in the float type
    idx = torch.arange(n, device=masks.device, dtype=torch.int64).reshape(fg.shape)
    left = torch.nn.functional.pad(fg[..., :-1], (1, 0))  # left neighbour is foreground
    run = torch.where(fg & ~left, idx, 0).cummax(-1).values.reshape(-1)  # (n,) first pixel of each pixel's run
    big = float(n)
    labels = torch.where(fg, idx.to(ftype), big)  # (I, 1, H, W)
    flat_fg = fg.reshape(-1)
    for _ in range(max_iters):  # propagation until a fixed point (a loop over iterations, not over data)
        new = torch.minimum(labels, -torch.nn.functional.max_pool2d(-labels, 3, stride=1, padding=1))
        new = torch.where(fg, new, big).reshape(-1)  # (n,)
        for _ in range(2):  # pointer jumping: a label's label is as good and smaller
            new = torch.minimum(new, new[new.long().clamp_max(n - 1)])
        new = torch.where(flat_fg, new, big)  # background read the last pixel's label above: not a run's
        least = torch.full_like(new, big).scatter_reduce_(0, run, new, "amin")  # smallest label of each run
        new = torch.where(flat_fg, least[run], big).reshape(labels.shape)
        if torch.equal(new, labels):
            break
        labels = new
    lab = labels.reshape(-1).long().clamp_max(n - 1)
    sizes = torch.bincount(lab[flat_fg], minlength=n)  # (n,) pixels per root label
    return (flat_fg & (sizes[lab] >= min_px)).reshape(masks.shape)
