"""Silhouettes: ``BackgroundModel`` (a per-pixel mixture of Gaussians fitted by EM to frames of the empty scene,
and the foreground test) in ``model``, its EM in ``_mixture``, mask clean-up in ``cleanup``."""

from limbtorch.silhouette.cleanup import clean_masks, remove_small_blobs
from limbtorch.silhouette.model import BackgroundModel

__all__ = ["BackgroundModel", "clean_masks", "remove_small_blobs"]
