"""Proposals initialise a loose-limbed body tracker: the measurement of Figure 4 of Bhatia et al. (2004).

A ten-part loose-limbed body model (torso root; head, arms, thighs, calves) is inferred by particle belief
propagation (``limbtorch.tracking``) on two consecutive test frames of the built-in capture. Local evidence:
limbtorch's likelihood ratio at each particle's centre (the seven detected limbs) plus the share of points along
its axis that fall on every view's silhouette (all ten parts; the only evidence of torso and thighs). Limbs whose
proposals are used draw their first particles from ``Proposals.sample``; the others, and the parts the detector
does not model, uniformly over their box and all rotations. Error = mean distance between the true and estimated
limb endpoints (all ten parts), mm, per iteration, averaged over independent runs and the two frames.

    python examples/tracker_init.py                 # built-in capture (600 frames, 640x480), fit on 0-499
    python examples/tracker_init.py --quick         # small capture, a few seconds of inference; asserts the order

The fitted detector is cached (``--model``, default under ``./limbtorch-demo/``); ``--output`` gets
``tracker_init.png``, ``tracker_init.md`` and ``tracker_init.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import torch

import limbtorch as lt
from limbtorch import tracking
from limbtorch.body import JOINT_NAMES, LIMB_NAMES, limb_endpoints

SETTINGS: dict[str, tuple[str, ...]] = {
    "no proposals": (),
    "head": ("head",),
    "head + calves": ("head", "left_calf", "right_calf"),
    "all seven limbs": lt.body.PAPER_LIMB_NAMES,
}
FULL = {"frames": 600, "size": (480, 640), "train": 500, "test": 550, "background": 60, "config": {}}
QUICK = {"frames": 100, "size": (96, 128), "train": 80, "test": 85, "background": 20,
         "config": {"n_rays": 500, "max_candidates": 512, "crop_size_px": (12, 12), "background_per_frame": 8}}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="small capture, fewer particles/iterations; asserts the order")
    p.add_argument("--output", type=Path, default=Path("limbtorch-tracker"), help="folder for the plot and tables")
    p.add_argument("--model", type=Path, default=None, help="detector cache (fitted and saved when missing)")
    p.add_argument("--frame", type=int, default=None, help="first of the two test frames (default 550 / 130)")
    p.add_argument("--runs", type=int, default=5, help="independent runs per setting")
    p.add_argument("--particles", type=int, default=None, help="particles per part (default 200 / 100)")
    p.add_argument("--iterations", type=int, default=None, help="message-passing iterations (default 30 / 15)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    return p.parse_args(argv)


def load_detector(cap: lt.Capture, setup: dict, path: Path, device: str) -> lt.Detector:
    """The cached detector at ``path``, or one fitted on the first ``setup['train']`` frames (then saved)."""
    if path.exists():
        try:
            return lt.Detector.load(path, device=device)
        except ValueError as err:  # a cache from another limbtorch version: fit again
            print(f"cannot use the cached detector ({err}); fitting a new one", flush=True)
    print(f"fitting the detector on frames 0-{setup['train'] - 1} (cached at {path}) ...", flush=True)
    start = time.perf_counter()
    det = lt.Detector.fit(cap, range(setup["train"]), lt.DetectorConfig(**setup["config"]), progress=False)
    print(f"  fitted in {time.perf_counter() - start:.1f} s", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    det.save(path)
    return det


def make_evidence(det: lt.Detector, model: tracking.BodyModel, frames: torch.Tensor, *, temperature: float,
                  silhouette_weight: float):
    """Log local evidence of (B, R, P, S) particles: detector ratio / temperature + silhouette coverage."""
    masks = det.background.foreground(frames, prior_fg=det.config.fg_prior)  # (B, V, H, W)
    rig32 = det.rig.to(dtype=torch.float32)  # silhouette look-ups need no float64 projection
    det_parts = torch.tensor([model.parts.index(n) for n in det.limbs], device=frames.device)  # (L,)

    def evidence(particles: tracking.Particles) -> torch.Tensor:
        centre, rotation = particles.centre, particles.rotation  # (B, R, P, S, 3), (B, R, P, S, 3, 3)
        b, r, p, s, _ = centre.shape
        ends = model.endpoints(centre, rotation).reshape(b, -1, 2, 3)  # (B, R*P*S, 2, 3)
        cover = tracking.silhouette_coverage(masks, rig32, ends, samples=6).reshape(b, r, p, s)
        log_phi = silhouette_weight * (cover - 1)  # (B, R, P, S): 0 inside every silhouette
        pos = centre.index_select(2, det_parts).permute(0, 2, 1, 3, 4).reshape(b, len(det_parts), r * s, 3)
        ratio = tracking.score_limbs(det, frames, pos, masks).reshape(b, -1, r, s).permute(0, 2, 1, 3)  # (B, R, L, S)
        return log_phi.index_add(2, det_parts, ratio / temperature)

    return evidence


def initial_particles(model: tracking.BodyModel, props: lt.Proposals, use: torch.Tensor, n: int,
                      gen: torch.Generator) -> tracking.Particles:
    """(B, R, P, n) particles: uniform, except parts with ``use[r, p]`` (and proposals) sampled from the proposals."""
    b, r = props.num_frames, use.shape[0]
    init = tracking.uniform_particles(model, (b, r), n, gen)
    draws = props.sample(r * n, gen, temperature=50.0, position_sigma_m=0.03, axis_kappa=100.0)  # (B, L, r*n)
    idx = torch.tensor([model.parts.index(name) for name in props.limbs], device=use.device)  # (L,)
    pos = draws.position.unflatten(2, (r, n)).permute(0, 2, 1, 3, 4).to(init.centre)  # (B, R, L, n, 3)
    # The roll comes from the matched training pose of the proposal each draw came from (its e1 column).
    e1 = torch.gather(props.rotation[..., 0], 2, draws.component[..., None].expand(-1, -1, -1, 3))  # (B, L, r*n, 3)
    ref = e1.unflatten(2, (r, n)).permute(0, 2, 1, 3, 4).to(pos)
    rot = tracking.rotations_from_axes(draws.axis.unflatten(2, (r, n)).permute(0, 2, 1, 3, 4).to(pos), ref)
    ok = (use[None, :, idx] & draws.valid[:, None, :])[..., None, None]  # (B, R, L, 1, 1)
    centre = init.centre.clone()
    rotation = init.rotation.clone()
    centre[:, :, idx] = torch.where(ok, pos, centre[:, :, idx])
    rotation[:, :, idx] = torch.where(ok[..., None], rot, rotation[:, :, idx])
    return tracking.Particles(centre, rotation)


def summarise(err_mm: torch.Tensor, names: list[str], threshold_mm: float = 100.0) -> list[dict]:
    """Per setting: final error and the first iteration (1-based) at or below ``threshold_mm``; err (I, settings)."""
    rows = []
    for k, name in enumerate(names):
        below = (err_mm[:, k] <= threshold_mm).nonzero()
        rows.append({"setting": name, "first_mm": float(err_mm[0, k]), "final_mm": float(err_mm[-1, k]),
                     "reaches_100mm_at": int(below[0]) + 1 if len(below) else None})
    return rows


def write_outputs(out: Path, err_mm: torch.Tensor, spread_mm: torch.Tensor, rows: list[dict], info: dict) -> None:
    """tracker_init.png (error vs iteration), tracker_init.md (table), tracker_init.json (all numbers)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    it = torch.arange(1, err_mm.shape[0] + 1)
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    for k, row in enumerate(rows):
        ax.plot(it, err_mm[:, k], label=row["setting"], lw=2)
        ax.fill_between(it, err_mm[:, k] - spread_mm[:, k], err_mm[:, k] + spread_mm[:, k], alpha=0.15)
    ax.axhline(100, color="grey", ls=":", lw=1)
    ax.set(xlabel="belief propagation iteration", ylabel="mean limb endpoint error (mm)", ylim=(0, None),
           title=f"Initialisation from limbtorch proposals\nmean ± s.e. of {info['runs']} runs x 2 frames, "
                 f"built-in capture at {info['image_size']}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "tracker_init.png")
    plt.close(fig)
    lines = [f"# Tracker initialisation (Bhatia et al. 2004, Fig. 4): {info['capture']}", "",
             f"Frames {info['frames']}, {info['runs']} runs each, {info['particles']} particles per part, "
             f"{info['iterations']} iterations; inference (proposals + message passing) {info['inference_s']:.1f} s "
             f"wall, "
             f"{info['inference_cpu_s']:.1f} s CPU on {info['device']} ({info['threads']} threads).", "",
             "| proposals used for | error after iteration 1 (mm) | final error (mm) | first iteration <= 100 mm |",
             "|---|---:|---:|---:|"]
    for r in rows:
        at = "never" if r["reaches_100mm_at"] is None else str(r["reaches_100mm_at"])
        lines.append(f"| {r['setting']} | {r['first_mm']:.0f} | {r['final_mm']:.0f} | {at} |")
    (out / "tracker_init.md").write_text("\n".join(lines) + "\n")
    (out / "tracker_init.json").write_text(json.dumps({**info, "rows": rows, "error_mm": err_mm.tolist()}, indent=1))


def run_settings(det: lt.Detector, model: tracking.BodyModel, frames: torch.Tensor, truth: torch.Tensor, *,
                 runs: int, particles: int, iterations: int, seed: int) -> torch.Tensor:
    """All settings x runs in one batch: (I, settings, B * runs, P) endpoint errors, mm; truth (B, P, 2, 3)."""
    gen = torch.Generator(device=frames.device).manual_seed(seed)
    props = det.propose(frames)
    use = torch.tensor([[p in SETTINGS[n] for p in model.parts] for n in SETTINGS], device=frames.device)
    use = use.repeat_interleave(runs, 0)  # (R, P): settings x runs
    init = initial_particles(model, props, use, particles, gen)
    evidence = make_evidence(det, model, frames, temperature=100.0, silhouette_weight=10.0)
    _, _, ends = tracking.run_particle_bp(model, init, evidence, iterations=iterations, generator=gen)
    err = (ends - truth[None, :, None]).norm(dim=-1).mean(-1) * 1000  # (I, B, R, P) mm
    return err.unflatten(2, (len(SETTINGS), runs)).permute(0, 2, 1, 3, 4).flatten(2, 3).cpu()


def main(argv: list[str] | None = None) -> int:
    """Fit or load the detector, run the four settings together, write the figure and tables."""
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    setup = QUICK if args.quick else FULL
    particles = args.particles or (100 if args.quick else 200)
    iterations = args.iterations or (15 if args.quick else 30)
    test = [setup["test"], setup["test"] + 1] if args.frame is None else [args.frame, args.frame + 1]
    cap = lt.synthetic.make_capture(frames=setup["frames"], views=4, size=setup["size"], seed=0,
                                    background_frames=setup["background"], device=args.device)
    h, w = setup["size"]
    det = load_detector(cap, setup, args.model or Path("limbtorch-demo") / f"tracker-detector-{setup['frames']}x"
                        f"{h}x{w}.safetensors", args.device)
    joints = cap.joints[:, [cap.joint_names.index(n) for n in JOINT_NAMES]].float()  # (T, J, 3)
    model = tracking.fit_body_model(joints[: setup["train"]], LIMB_NAMES, box_margin_m=det.config.box_margin_m)
    frames = cap.frames(test)  # (B, V, 3, H, W)
    truth = limb_endpoints(joints[test], model.parts)  # (B, P, 2, 3)
    start, cpu = time.perf_counter(), time.process_time()
    err = run_settings(det, model, frames, truth, runs=args.runs, particles=particles, iterations=iterations,
                       seed=args.seed)  # (I, settings, B*runs, P), on the CPU (so the device is done)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    total = err.mean(-1)  # (I, settings, B*runs)
    err_mm, spread_mm = total.mean(-1), total.std(-1) / math.sqrt(total.shape[-1])
    rows = summarise(err_mm, list(SETTINGS))
    for row, parts in zip(rows, err[-1].mean(1), strict=True):  # (settings, P) final error per part
        row["final_per_part_mm"] = dict(zip(model.parts, (round(float(x), 1) for x in parts), strict=True))
    info = {"capture": f"built-in, {setup['frames']} frames, {w}x{h}, detector fit on 0-{setup['train'] - 1}",
            "image_size": f"{w}x{h}", "frames": test, "runs": args.runs, "particles": particles,
            "iterations": iterations, "inference_s": seconds, "inference_cpu_s": cpu, "device": str(frames.device),
            "threads": torch.get_num_threads()}
    write_outputs(args.output, err_mm, spread_mm, rows, info)
    print((args.output / "tracker_init.md").read_text())
    if args.quick and not rows[-1]["final_mm"] < rows[0]["final_mm"]:
        print("FAIL: with all proposals the final error should be below that without any", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
