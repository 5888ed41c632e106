"""``limbtorch synth``: render the built-in capture into a capture folder, optionally with a preview mosaic."""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from torch import Tensor

from limbtorch import body
from limbtorch.capture import Capture, FrameSource

__all__ = ["preview_mosaic", "register"]


class _Progress:
    """A FrameSource that forwards reads and advances a tqdm bar by the frames read."""

    def __init__(self, source: FrameSource, bar: object) -> None:
        self._source, self._bar = source, bar

    def __len__(self) -> int:
        return len(self._source)

    def read(self, indices: Sequence[int]) -> Tensor:
        out = self._source.read(indices)
        self._bar.update(len(indices))  # type: ignore[attr-defined]
        return out


def preview_mosaic(cap: Capture, frame: int, *, skeleton: bool = True) -> np.ndarray:
    """(rows*H, cols*W, 3) uint8 RGB mosaic of every view of one frame, the projected skeleton drawn on it.

    Bones are white lines, limbs of ``limbtorch.body`` are drawn over them in their colours, joints as dots.
    """
    import cv2

    images = cap.frames(frame)[0].permute(0, 2, 3, 1).cpu().numpy().copy()  # (V, H, W, 3)
    v, h, w = images.shape[:3]
    if skeleton and cap.joints is not None:
        joints = cap.joints[frame].to(cap.rig.dtype)  # (J, 3)
        pixels, _, valid = cap.rig.project(joints)  # (V, J, 2), (V, J)
        names = cap.joint_names or body.JOINT_NAMES
        idx = {n: i for i, n in enumerate(names)}
        pix = pixels.cpu().numpy()
        ok = valid.cpu().numpy()
        for k in range(v):  # drawing, at the edge: a loop over views is fine
            img = np.ascontiguousarray(images[k])
            thick = max(1, round(w / 320))
            for a, b in body.BONES:
                pa, pb = pix[k, idx[a]], pix[k, idx[b]]
                if ok[k, idx[a]] or ok[k, idx[b]]:
                    cv2.line(img, tuple(int(x) for x in pa.round()), tuple(int(x) for x in pb.round()),
                             (255, 255, 255), thick, cv2.LINE_AA)
            for lb in body.LIMBS:
                pa, pb = pix[k, idx[lb.proximal]], pix[k, idx[lb.distal]]
                color = (90, 90, 90) if lb.color == (0, 0, 0) else lb.color
                cv2.line(img, tuple(int(x) for x in pa.round()), tuple(int(x) for x in pb.round()), color,
                         thick + 1, cv2.LINE_AA)
            for j in range(pix.shape[1]):
                if ok[k, j]:
                    cv2.circle(img, tuple(int(x) for x in pix[k, j].round()), thick + 1, (255, 40, 40), -1,
                               cv2.LINE_AA)
            cv2.putText(img, f"{cap.rig.names[k]}  frame {frame}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX,
                        0.6 * thick, (255, 255, 255), thick, cv2.LINE_AA)
            images[k] = img
    cols = math.ceil(math.sqrt(v))
    rows = math.ceil(v / cols)
    mosaic = np.zeros((rows * h, cols * w, 3), dtype=np.uint8)
    for k in range(v):
        r, c = divmod(k, cols)
        mosaic[r * h:(r + 1) * h, c * w:(c + 1) * w] = images[k]
    return mosaic


def _run(args: argparse.Namespace) -> int:
    import cv2
    from tqdm import tqdm

    from limbtorch.synthetic.capture import make_capture

    for name in ("noise", "drift", "fps"):
        if not math.isfinite(getattr(args, name)):
            raise ValueError(f"--{name}: expected a finite number, got {getattr(args, name)}")
    if args.preview is not None and args.preview.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"--preview: expected a .png (or .jpg) file, got {args.preview}")
    if args.out.exists() and not args.overwrite:
        raise ValueError(f"{args.out}: already exists (pass --overwrite to replace it)")
    motion = "circle" if args.bvh is None else args.bvh
    cap = make_capture(frames=args.frames, views=args.views, size=(args.size[0], args.size[1]), seed=args.seed,
                       motion=motion, fps=args.fps, background_frames=args.background_frames,
                       noise_sigma=args.noise, illumination_drift=args.drift, bvh_units=args.bvh_units)
    if args.preview is not None:
        frame = len(cap) // 2 if args.preview_frame is None else args.preview_frame
        if not 0 <= frame < len(cap):
            raise ValueError(f"--preview-frame: expected a frame in [0, {len(cap)}), got {frame}")
        out = Path(args.preview)
        out.parent.mkdir(parents=True, exist_ok=True)
        mosaic = preview_mosaic(cap, frame)
        if not cv2.imwrite(str(out), cv2.cvtColor(mosaic, cv2.COLOR_RGB2BGR)):
            raise ValueError(f"--preview: could not write {out}")
        print(f"preview: {out}")
    total = len(cap) + args.background_frames
    with tqdm(total=total, unit="frame", desc="limbtorch synth", disable=args.quiet) as bar:
        bg = _Progress(cap._background, bar) if cap.has_background else None  # type: ignore[arg-type]
        wrapped = Capture(cap.rig, _Progress(cap._frames, bar), background=bg, joints=cap.joints,
                          joint_names=cap.joint_names, fps=cap.fps)
        path = wrapped.save(args.out, overwrite=args.overwrite)
    print(f"wrote {path}: {len(cap)} frames, {cap.rig.num_views} views {cap.rig.sizes[0]}, "
          f"{args.background_frames} background frames, seed {args.seed}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``limbtorch synth`` to the command line."""
    p = subparsers.add_parser("synth", help="render the built-in synthetic capture into a capture folder",
                              description="Render a textured person walking (a circle, or a BVH file), seen by "
                                          "calibrated cameras, into a capture folder with exact ground truth.")
    p.add_argument("out", type=Path, help="capture folder to write")
    p.add_argument("--frames", type=int, default=600, help="frames to render (default 600)")
    p.add_argument("--views", type=int, default=4, help="cameras (default 4)")
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"), help="image size")
    p.add_argument("--seed", type=int, default=0, help="chooses the person, the walk's variation, the noise")
    p.add_argument("--bvh", type=Path, default=None, help="drive the person with this BVH file")
    p.add_argument("--bvh-units", choices=("m", "cm", "mm", "in", "ft", "cmu"), default=None,
                   help="units of the BVH file (cmu: the CMU database's 1/0.45 inch; default: guessed from the legs)")
    p.add_argument("--fps", type=float, default=25.0, help="frame rate (default 25)")
    p.add_argument("--background-frames", type=int, default=60, help="frames of the empty room (default 60)")
    p.add_argument("--noise", type=float, default=2.0, help="sensor noise sigma, 8-bit levels (default 2)")
    p.add_argument("--drift", type=float, default=0.0, help="slow illumination drift amplitude (default 0)")
    p.add_argument("--preview", type=Path, default=None, help="also write a PNG mosaic with the skeleton drawn")
    p.add_argument("--preview-frame", type=int, default=None, help="frame of the preview (default: the middle)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
