"""``Proposals``: the scored 3D limb hypotheses a tracker starts from, and what a tracker needs of them."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch
from torch import Tensor

from limbtorch._check import check_count, check_non_negative, check_positive, check_shape

__all__ = ["Proposals", "LimbSamples"]


@dataclass(frozen=True)
class LimbSamples:
    """Draws from the proposals' mixture, per frame and limb.

    position: (B, L, S, 3) world frame, metres.
    axis: (B, L, S, 3) unit vectors, proximal -> distal.
    component: (B, L, S) int64; component[b, l, s] = k means draw s came from proposal k.
    valid: (B, L) bool, the limb had at least one valid proposal (otherwise its draws are zeros).
    """

    position: Tensor
    axis: Tensor
    component: Tensor
    valid: Tensor


@dataclass(frozen=True)
class Proposals:
    """Top-K hypotheses per limb and frame, sorted by log_ratio, descending.

    limbs: L limb names, in order.
    position: (B, L, K, 3) world frame, metres: the limb centre (candidate point plus the matched pose's
        centre offset).
    axis: (B, L, K, 3) unit vectors, proximal -> distal joint, of the matched training pose.
    rotation: (B, L, K, 3, 3) rotation of the matched training pose (columns x, y, axis).
    log_ratio: (B, L, K) log P(x | limb) - log P(x | background); -inf where not valid. With
        ``DetectorConfig.apart_m`` a twin limb's (left/right calves, upper and lower arms) is that less what its
        twin loses by making room for it (``scoring.apart_twins``): never higher. With ``DetectorConfig.support_m``
        a proposal outside its limb's best-supported place scoring at or above that place's best is lowered to just
        below it (``scoring.support_first``; several may share that value): never higher. ``elbow_deg`` and
        ``joint_sigma_m`` lower proposals the same way (``scoring.clear_of``, ``scoring.joint_first``);
        ``silhouette_cost`` takes off what a proposal's limb segment misses of the silhouettes
        (``scoring.off_silhouette``); after these two, ``apart_m``'s rule runs once more on what they left (a twin's
        proposals can lose twice).
    train_index: (B, L, K) int64; train_index[b, l, k] = t means proposal k of limb l in frame b took its pose
        from training frame t (-1 where not valid).
    valid: (B, L, K) bool.
    """

    limbs: tuple[str, ...]
    position: Tensor
    axis: Tensor
    rotation: Tensor
    log_ratio: Tensor
    train_index: Tensor
    valid: Tensor

    def __post_init__(self) -> None:
        dims: dict[str, int] = {"L": len(self.limbs)}
        check_shape(self.position, "B L K 3", "position", dims)
        check_shape(self.axis, "B L K 3", "axis", dims)
        check_shape(self.rotation, "B L K 3 3", "rotation", dims)
        check_shape(self.log_ratio, "B L K", "log_ratio", dims)
        check_shape(self.train_index, "B L K", "train_index", dims)
        check_shape(self.valid, "B L K", "valid", dims)

    @classmethod
    def cat(cls, parts: list[Proposals] | tuple[Proposals, ...]) -> Proposals:
        """Proposals of consecutive frame batches joined along B (the same limbs and K)."""
        if not parts:
            raise ValueError("parts: expected at least one Proposals, got none")
        return cls(parts[0].limbs, *(torch.cat([getattr(p, f) for p in parts]) for f in
                                     ("position", "axis", "rotation", "log_ratio", "train_index", "valid")))

    @property
    def num_frames(self) -> int:
        """B."""
        return self.position.shape[0]

    @property
    def top_k(self) -> int:
        """K."""
        return self.position.shape[2]

    def limb_index(self, name: str) -> int:
        """Index of a limb name; ValueError for an unknown one."""
        if name not in self.limbs:
            raise ValueError(f"limb: unknown limb {name!r}; expected one of {self.limbs}")
        return self.limbs.index(name)

    def _map(self, fn) -> Proposals:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return Proposals(**{k: (v if k == "limbs" else fn(v)) for k, v in values.items()})

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Proposals:
        """A copy on ``device``, floating tensors in ``dtype``."""
        return self._map(lambda t: t.to(device=device, dtype=dtype if t.is_floating_point() else None))

    def __getitem__(self, frames: int | slice | Tensor) -> Proposals:
        """The proposals of some frames (an int keeps the frame axis, B = 1)."""
        if isinstance(frames, int) and not isinstance(frames, bool):
            if not -self.num_frames <= frames < self.num_frames:
                raise IndexError(f"frames: frame {frames} out of range for {self.num_frames} frames")
            frames %= self.num_frames
            index: int | slice | Tensor = slice(frames, frames + 1)
        else:
            index = frames
        return self._map(lambda t: t[index])

    def select(self, limbs: list[str] | tuple[str, ...]) -> Proposals:
        """The proposals of some limbs, in the given order."""
        idx = [self.limb_index(n) for n in limbs]
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out = {k: (tuple(limbs) if k == "limbs" else v[:, idx]) for k, v in out.items()}
        return Proposals(**out)

    def best(self) -> Proposals:
        """The MAP proposal of each limb and frame (K = 1)."""
        return self._map(lambda t: t[:, :, :1])

    def ranked_by(self, scores: Tensor) -> Proposals:
        """The same proposals with new ranking scores (B, L, K) as their log ratios, sorted by them, descending
        (stable: equal scores keep their order); a re-ranking rule's output (``scoring.joint_first``)."""
        check_shape(scores, f"{self.num_frames} {len(self.limbs)} {self.top_k}", "scores")
        if scores.dtype != self.log_ratio.dtype or scores.device != self.log_ratio.device:
            raise ValueError(f"scores: expected {self.log_ratio.dtype} on {self.log_ratio.device} (those of "
                             f"log_ratio), got {scores.dtype} on {scores.device}")
        order = scores.argsort(dim=-1, descending=True, stable=True)  # (B, L, K)

        def take(t: Tensor) -> Tensor:
            return torch.gather(t, 2, order.view(*order.shape, *([1] * (t.dim() - 3))).expand_as(t))

        return replace(self._map(take), log_ratio=take(scores))

    def weights(self, temperature: float = 1.0) -> Tensor:
        """(B, L, K) normalised weights softmax(log_ratio / temperature) over valid proposals; zeros where none.

        Args:
            temperature: > 0; larger flattens the weights (log ratios are sums over D pixels and very peaked).
        """
        if not temperature > 0:
            raise ValueError(f"temperature: expected a positive number, got {temperature}")
        scores = torch.where(self.valid, self.log_ratio / temperature, self.log_ratio.new_tensor(float("-inf")))
        any_valid = self.valid.any(-1, keepdim=True)
        safe = torch.where(any_valid, scores, torch.zeros_like(scores))
        return torch.where(any_valid, torch.softmax(safe, -1), torch.zeros_like(scores))

    def sample(self, n: int, generator: torch.Generator | None = None, *, temperature: float = 1.0,
               position_sigma_m: float = 0.03, axis_kappa: float = 100.0) -> LimbSamples:
        """Draw from the mixture around the proposals: pick a proposal by ``weights(temperature)``, jitter its
        position with an isotropic Gaussian and its axis with a von Mises-Fisher-like perturbation.

        Args:
            n: draws per frame and limb.
            generator: source of randomness (on the proposals' device); None uses torch's default.
            temperature: softmax temperature of the component weights.
            position_sigma_m: standard deviation of the position jitter, metres.
            axis_kappa: concentration of the axis jitter (tangent-plane Gaussian of std 1/sqrt(kappa) rad).

        Returns:
            ``LimbSamples`` (B, L, n, ...).
        """
        check_count(n, "n")
        check_non_negative(position_sigma_m, "position_sigma_m")
        check_positive(axis_kappa, "axis_kappa")
        w = self.weights(temperature)  # (B, L, K)
        b, l_, k = w.shape
        valid = w.sum(-1) > 0  # (B, L)
        probs = torch.where(valid[..., None], w, torch.ones_like(w)).reshape(-1, k)
        comp = torch.multinomial(probs, n, replacement=True, generator=generator).reshape(b, l_, n)  # (B, L, n)
        pos = torch.gather(self.position, 2, comp[..., None].expand(-1, -1, -1, 3))  # (B, L, n, 3)
        axis = torch.gather(self.axis, 2, comp[..., None].expand(-1, -1, -1, 3))
        noise = torch.randn(b, l_, n, 6, generator=generator, device=pos.device, dtype=pos.dtype)
        pos = pos + position_sigma_m * noise[..., :3]
        tangent = noise[..., 3:] - (noise[..., 3:] * axis).sum(-1, keepdim=True) * axis  # (B, L, n, 3)
        axis = torch.nn.functional.normalize(axis + tangent / axis_kappa**0.5, dim=-1)
        zero = ~valid[..., None, None]
        return LimbSamples(pos.masked_fill(zero, 0.0), axis.masked_fill(zero, 0.0), comp, valid)
