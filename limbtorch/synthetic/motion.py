"""A procedural walk around a circle: gait curves for hips, knees, feet and arms, heading along the tangent, the
stance foot on the floor, and small smooth variation between strides (speed, cadence, swing, head turns).

Gait curves follow the textbook sagittal-plane averages (Winter, *Biomechanics and Motor Control of Human
Movement*, 2009): hip flexion +25 deg at heel strike to -10 deg at toe off, knee flexion peaking near 60 deg
in swing, foot flat in mid stance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from limbtorch import body
from limbtorch.synthetic.subject import Subject, foot_spheres, place_head

__all__ = ["Motion", "walk_circle"]

# Gait cycle fraction (0 = heel strike) -> angle in degrees.
_HIP = ((0.0, 0.1, 0.3, 0.5, 0.6, 0.7, 0.85, 0.95), (25.0, 22.0, 8.0, -8.0, -10.0, 0.0, 22.0, 26.0))
_KNEE = ((0.0, 0.12, 0.3, 0.42, 0.55, 0.62, 0.72, 0.8, 0.9, 0.97), (4.0, 16.0, 6.0, 4.0, 22.0, 38.0, 60.0, 50.0,
                                                                     20.0, 5.0))
_FOOT = ((0.0, 0.06, 0.12, 0.4, 0.5, 0.6, 0.68, 0.75, 0.85, 0.95), (16.0, 6.0, 0.0, 0.0, -10.0, -32.0, -28.0, -8.0,
                                                                     4.0, 14.0))
_STANCE_EXCURSION = 0.73  # ankle travel relative to the hip over stance with the curves above, nominal legs (m)


@dataclass(frozen=True)
class Motion:
    """Joint trajectories of one person.

    joints: (T, J, 3) float64, ``limbtorch.body.JOINT_NAMES`` order, world frame (z up, floor z = 0), metres.
    toes: (T, 2, 3) float64 left and right toe tips, metres.
    fps: frames per second.
    scale: body size relative to the nominal 1.75 m adult (sizes the hands, feet and head when rendering).
    """

    joints: Tensor
    toes: Tensor
    fps: float
    scale: float

    def __len__(self) -> int:
        return self.joints.shape[0]


def _curve(u: Tensor, table: tuple[tuple[float, ...], tuple[float, ...]]) -> Tensor:
    """Periodic linear interpolation of a keyframe table at cycle fractions ``u`` (any shape), degrees."""
    knots = torch.tensor((*table[0], 1.0), dtype=u.dtype)
    values = torch.tensor((*table[1], table[1][0]), dtype=u.dtype)
    u = torch.remainder(u, 1.0)
    i = (torch.searchsorted(knots, u, right=True) - 1).clamp(0, len(knots) - 2)
    w = (u - knots[i]) / (knots[i + 1] - knots[i])
    return values[i] + w * (values[i + 1] - values[i])


def _smooth_noise(t: Tensor, channels: int, knot_s: float, gen: torch.Generator) -> Tensor:
    """(channels, T) smooth unit-scale noise: random knots every ``knot_s`` seconds, cosine-interpolated."""
    n = int(t[-1].item() / knot_s) + 2
    knots = torch.randn(channels, n + 1, generator=gen, dtype=torch.float64)
    x = t / knot_s
    i = x.floor().long().clamp(0, n - 1)
    w = (1 - torch.cos(math.pi * (x - i))) / 2
    return knots[:, i] * (1 - w) + knots[:, i + 1] * w


def _rot(a: Tensor, b: Tensor, angle: Tensor) -> tuple[Tensor, Tensor]:
    """Rotate 2D components (a, b) by ``angle`` radians."""
    c, s = angle.cos(), angle.sin()
    return a * c - b * s, a * s + b * c


def _leg(u: Tensor, hip: Tensor, side: float, sub: Subject, s: float, hip_gain: Tensor, knee_gain: Tensor
         ) -> tuple[Tensor, Tensor, Tensor]:
    """Knee, ankle, toe tip (T, 3) in the body frame (forward, left, up) for one leg at cycle fractions ``u``."""
    hip_deg = 9.0 + hip_gain * (_curve(u, _HIP) - 9.0)
    knee_deg = _curve(u, _KNEE) * knee_gain
    alpha = torch.deg2rad(hip_deg)
    beta = alpha - torch.deg2rad(knee_deg)
    pitch = torch.deg2rad(_curve(u, _FOOT))
    lt, lc = 0.43 * s * sub.thigh, 0.43 * s * sub.calf
    inward = -side * hip.new_tensor([0.0, 1.0, 0.0])
    knee = hip + torch.stack([lt * alpha.sin(), torch.zeros_like(alpha), -lt * alpha.cos()], -1) + 0.02 * s * inward
    ankle = knee + torch.stack([lc * beta.sin(), torch.zeros_like(beta), -lc * beta.cos()], -1) + 0.015 * s * inward
    tf, tu = _rot(torch.full_like(pitch, 0.19 * s), torch.full_like(pitch, -0.05 * s), pitch)
    toe = ankle + torch.stack([tf, torch.zeros_like(tf), tu], -1)
    return knee, ankle, toe


def _arm(u: Tensor, shoulder: Tensor, side: float, sub: Subject, s: float, swing: Tensor) -> tuple[Tensor, Tensor]:
    """Elbow and wrist (T, 3) in the body frame for one arm; ``u`` is the same-side leg's cycle fraction."""
    amp = 18.0 * swing
    gamma = torch.deg2rad(2.0 - amp * torch.cos(2 * math.pi * u))
    flex = torch.deg2rad(14.0 + 14.0 * (1 - torch.cos(2 * math.pi * u)) / 2 * swing.clamp(0, 2))
    out = side * shoulder.new_tensor([0.0, 1.0, 0.0])
    lu, lf = 0.30 * s * sub.upper_arm, 0.26 * s * sub.lower_arm
    ab_u, ab_f = math.radians(7.0), math.radians(10.0)
    elbow = shoulder + lu * (math.cos(ab_u) * torch.stack([gamma.sin(), torch.zeros_like(gamma), -gamma.cos()], -1)
                             + math.sin(ab_u) * out)
    fore = gamma + flex
    wrist = elbow + lf * (math.cos(ab_f) * torch.stack([fore.sin(), torch.zeros_like(fore), -fore.cos()], -1)
                          + math.sin(ab_f) * out)
    return elbow, wrist


def walk_circle(frames: int, fps: float, subject: Subject, *, radius_m: float = 1.5, speed_mps: float = 1.1,
                cadence_spm: float = 105.0, arm_swing: float = 1.0, knee_flexion: float = 1.0,
                variation: float = 1.0, clockwise: bool = False, seed: int = 0) -> Motion:
    """A person walking a circle centred on the origin, facing along the tangent.

    Args:
        frames: number of frames T >= 1.
        fps: frame rate, Hz.
        subject: body proportions.
        radius_m: radius of the circle, metres.
        speed_mps: mean walking speed, m/s.
        cadence_spm: steps per minute (two steps per stride).
        arm_swing: arm swing amplitude relative to normal (0 = arms still).
        knee_flexion: knee flexion relative to normal.
        variation: amplitude of the smooth stride-to-stride variation (0 = perfectly periodic).
        clockwise: walk clockwise (seen from above) instead of counter-clockwise.
        seed: seeds the variation and the starting point on the circle.

    Returns:
        ``Motion`` at ``fps``.
    """
    for name, value in (("frames", frames), ("fps", fps), ("radius_m", radius_m), ("speed_mps", speed_mps),
                        ("cadence_spm", cadence_spm)):
        if not value > 0:
            raise ValueError(f"{name}: expected a positive value, got {value}")
    gen = torch.Generator().manual_seed(int(seed) * 1000003 + 5)
    s = subject.scale
    t = torch.arange(int(frames), dtype=torch.float64) / fps  # (T,)
    noise = variation * _smooth_noise(t, 8, 1.2, gen)  # (8, T)
    theta0 = float(torch.rand(1, generator=gen, dtype=torch.float64)) * 2 * math.pi
    speed = speed_mps * (1 + 0.04 * noise[0])
    radius = radius_m * (1 + 0.03 * noise[7])
    sign = -1.0 if clockwise else 1.0
    theta = theta0 + sign * torch.cumsum(speed / radius, 0) / fps  # (T,) angle on the circle
    stride_hz = cadence_spm / 120.0 * (1 + 0.03 * noise[1])
    phase = torch.cumsum(stride_hz, 0) / fps  # (T,) strides walked
    u_left, u_right = phase, phase + 0.5

    stride_m = speed_mps / stride_hz.mean()
    leg = (subject.thigh + subject.calf) / 2
    hip_gain = (0.6 * stride_m / (_STANCE_EXCURSION * s * leg)).clamp(0.5, 1.6) * (1 + 0.06 * noise[2])
    knee_gain = knee_flexion * (1 + 0.08 * noise[3])
    swing = arm_swing * (1 + 0.12 * noise[4])

    zero = torch.zeros_like(t)
    pelvis_yaw = torch.deg2rad(-5.0 * torch.cos(2 * math.pi * u_left))
    sway = 0.02 * s * torch.sin(2 * math.pi * u_left)
    hip_w = 0.085 * s * subject.hip_width
    hf, hl = _rot(zero, torch.full_like(t, hip_w), pelvis_yaw)  # left hip offset (forward, left)
    left_hip = torch.stack([hf, hl + sway, zero], -1)  # (T, 3) body frame, pelvis height 0 for now
    right_hip = torch.stack([-hf, -hl + sway, zero], -1)
    legs = [_leg(u, h, side, subject, s, hip_gain, knee_gain) for u, h, side in
            ((u_left, left_hip, 1.0), (u_right, right_hip, -1.0))]
    lowest = torch.stack([torch.minimum(hc[..., 2] - rh, tc[..., 2] - rt) for hc, tc, rh, rt in
                          (foot_spheres(a, to, s) for _, a, to in legs)], 0).amin(0)  # (T,)
    up = t.new_tensor([0.0, 0.0, 1.0])
    lift = -lowest[:, None] * up  # raise everything so the lower foot touches the floor

    pelvis = torch.stack([zero, sway, zero], -1)
    lean = torch.deg2rad(4.0 + 1.5 * noise[5])
    torso_len = 0.55 * s * subject.torso
    neck = pelvis + torso_len * torch.stack([lean.sin(), zero, lean.cos()], -1)
    shoulder_yaw = torch.deg2rad(5.0 * torch.cos(2 * math.pi * u_left))
    sh_w = 0.185 * s * subject.shoulder_width
    sf, sl = _rot(zero, torch.full_like(t, sh_w), shoulder_yaw)
    drop = -0.05 * s * up
    left_sh = neck + drop + torch.stack([sf, sl, zero], -1)
    right_sh = neck + drop + torch.stack([-sf, -sl, zero], -1)
    arms = [_arm(u, sh, side, subject, s, swing) for u, sh, side in ((u_left, left_sh, 1.0), (u_right, right_sh, -1.0))]
    head_yaw = torch.deg2rad(10.0 * noise[6])
    head_pitch = torch.deg2rad(-2.0 + 3.0 * noise[5])
    hfwd = torch.stack([head_yaw.cos(), head_yaw.sin(), zero], -1)
    head_up = torch.stack([head_pitch.sin() * head_yaw.cos(), head_pitch.sin() * head_yaw.sin(), head_pitch.cos()], -1)
    head_top, nose = place_head(neck, head_up, hfwd, subject, s)

    local = {"head_top": head_top, "neck": neck, "nose": nose, "left_shoulder": left_sh, "right_shoulder": right_sh,
             "left_elbow": arms[0][0], "right_elbow": arms[1][0], "left_wrist": arms[0][1],
             "right_wrist": arms[1][1], "pelvis": pelvis, "left_hip": left_hip, "right_hip": right_hip,
             "left_knee": legs[0][0], "right_knee": legs[1][0], "left_ankle": legs[0][1], "right_ankle": legs[1][1]}
    joints = torch.stack([local[n] for n in body.JOINT_NAMES], 1) + lift[:, None]  # (T, J, 3) body frame
    toes = torch.stack([legs[0][2], legs[1][2]], 1) + lift[:, None]  # (T, 2, 3)

    centre = torch.stack([radius * theta.cos(), radius * theta.sin(), zero], -1)  # (T, 3)
    forward = sign * torch.stack([-theta.sin(), theta.cos(), zero], -1)  # tangent
    left = torch.linalg.cross(up.expand_as(forward), forward)
    frame = torch.stack([forward, left, up.expand_as(forward)], -1)  # (T, 3, 3) body -> world
    return Motion(joints=torch.einsum("tij,tnj->tni", frame, joints) + centre[:, None],
                  toes=torch.einsum("tij,tnj->tni", frame, toes) + centre[:, None], fps=float(fps), scale=s)
