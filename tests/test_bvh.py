"""Tests for limbtorch.synthetic.bvh: parsing, forward kinematics, retargeting the real figure-eight walk."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from limbtorch import body
from limbtorch.synthetic import make_capture, sample_subject
from limbtorch.synthetic.bvh import bvh_motion, forward_kinematics, read_bvh
from limbtorch.synthetic.subject import foot_spheres
from tests.conftest import data_path

# A minimal skeleton with every joint we need (offsets in cm, y up, toes along +z).
_TINY = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Spine
  {
    OFFSET 0 20 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT Neck
    {
      OFFSET 0 30 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT Head
      {
        OFFSET 0 10 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        End Site
        {
          OFFSET 0 15 0
        }
      }
    }
{arms}
  }
{legs}
}
MOTION
Frames: {frames}
Frame Time: 0.1
{rows}
"""
_ARM = """    JOINT {S}Arm
    {{
      OFFSET {x} 25 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT {S}ForeArm
      {{
        OFFSET {x} 0 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        JOINT {S}Hand
        {{
          OFFSET {x} 0 0
          CHANNELS 3 Zrotation Xrotation Yrotation
          End Site
          {{
            OFFSET 8 0 0
          }}
        }}
      }}
    }}
"""
_LEG = """  JOINT {S}UpLeg
  {{
    OFFSET {x} 0 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    JOINT {S}Leg
    {{
      OFFSET 0 -43 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      JOINT {S}Foot
      {{
        OFFSET 0 -43 0
        CHANNELS 3 Zrotation Xrotation Yrotation
        End Site
        {{
          OFFSET 0 -5 19
        }}
      }}
    }}
  }}
"""


def _tiny_bvh(frames: int = 3, rows: list[list[float]] | None = None, scale: float = 1.0) -> str:
    arms = _ARM.format(S="Left", x=18 * scale) + _ARM.format(S="Right", x=-18 * scale)
    legs = _LEG.format(S="Left", x=9 * scale) + _LEG.format(S="Right", x=-9 * scale)
    n_channels = 6 + 3 * (3 + 6 + 6)
    if rows is None:
        rows = [[0.0, 92.0, 10.0 * f] + [0.0] * (n_channels - 3) for f in range(frames)]
    text = _TINY.replace("{arms}", arms).replace("{legs}", legs).replace("{frames}", str(frames))
    text = text.replace("{rows}", "\n".join(" ".join(f"{v:g}" for v in r) for r in rows))
    if scale != 1.0:
        text = text.replace("OFFSET 0 20 0", f"OFFSET 0 {20 * scale:g} 0")
    return text


def _write(tmp_path: Path, text: str, name: str = "m.bvh") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_parse_and_forward_kinematics(tmp_path):
    rows = [[0.0, 92.0, 0.0] + [0.0] * 48 for _ in range(2)]
    rows[1][3] = 90.0  # root Zrotation = 90 deg in frame 1
    bvh = read_bvh(_write(tmp_path, _tiny_bvh(2, rows)))
    assert bvh.names[:4] == ("Hips", "Spine", "Neck", "Head") and bvh.names[4] == "Head_end"
    assert bvh.motion.shape == (2, 51) and abs(bvh.fps - 10.0) < 1e-9
    pos, rot = forward_kinematics(bvh)
    spine = bvh.names.index("Spine")
    # Worked by hand: root at (0, 92, 0); spine offset (0, 20, 0); rotating 90 deg about z maps +y to -x.
    torch.testing.assert_close(pos[0, spine], torch.tensor([0.0, 112.0, 0.0], dtype=torch.float64))
    torch.testing.assert_close(pos[1, spine], torch.tensor([-20.0, 92.0, 0.0], dtype=torch.float64))
    assert torch.allclose(rot[1, spine] @ rot[1, spine].T, torch.eye(3, dtype=torch.float64))


def test_tiny_file_retargets_with_unit_guess(tmp_path):
    path = _write(tmp_path, _tiny_bvh(3))
    sub = sample_subject(0)
    motion = bvh_motion(path, 3, 10.0, sub)  # offsets in cm: legs 86 -> 0.86 m
    j = motion.joints
    assert j.shape == (3, len(body.JOINT_NAMES), 3)
    leg = (j[:, body.JOINT_NAMES.index("left_knee")] - j[:, body.JOINT_NAMES.index("left_hip")]).norm(dim=-1)
    torch.testing.assert_close(leg, torch.full_like(leg, 0.43))
    assert abs(motion.scale - 1.0) < 1e-9
    # z is up, the person's left is on its left side, the root moved 10 cm per frame.
    assert (j[:, body.JOINT_NAMES.index("head_top"), 2] > j[:, body.JOINT_NAMES.index("pelvis"), 2] + 0.5).all()
    left = j[0, body.JOINT_NAMES.index("left_hip")] - j[0, body.JOINT_NAMES.index("right_hip")]
    torso = body.limb_poses(j[0]).rotation[body.LIMB_NAMES.index("torso")]
    assert (left @ torso[:, 1]) > 0
    step = (j[1:, body.JOINT_NAMES.index("pelvis")] - j[:-1, body.JOINT_NAMES.index("pelvis")]).norm(dim=-1)
    torch.testing.assert_close(step, torch.full_like(step, 0.10))
    inches = bvh_motion(path, 3, 10.0, sub, units="in")
    assert abs(inches.scale - 2.54) < 1e-9
    with pytest.raises(ValueError, match="units"):
        bvh_motion(path, 3, 10.0, sub, units="furlong")


def test_bad_files(tmp_path):
    good = _tiny_bvh(3)
    cases = {
        "truncated": (good.rsplit("\n", 3)[0], r"truncated\.bvh:\d+: truncated"),
        "channel": (good.replace("Zrotation Xrotation Yrotation", "Zrotation Wrotation Yrotation", 1),
                    r"m\.bvh:\d+: unknown channels"),
        "offset": (good.replace("OFFSET 0 20 0", "OFFSET 0 x 0"), r":\d+: OFFSET is not numeric"),
        "header": (good.replace("HIERARCHY", "HIERARCHIE"), "HIERARCHY"),
        "braces": (good.replace("MOTION", "}\nMOTION"), "unbalanced"),
        "no_motion": (good.split("MOTION")[0], "no MOTION"),
        "row": (good.replace("\n0 92 0 ", "\n0 92 ", 1), r":\d+: expected 51 numbers"),
        # found in review: NaN and inf values, an infinite frame time, a fractional channel count and rows past
        # the declared frames had been read
        "nan": (good.replace("OFFSET 0 20 0", "OFFSET 0 nan 0"), r":\d+: OFFSET is not finite"),
        "inf_row": (good.replace("\n0 92 0 ", "\n0 92 inf ", 1), "not finite"),
        "frame_time": (good.replace("Frame Time: 0.1", "Frame Time: inf"), "finite Frame Time"),
        "channels": (good.replace("CHANNELS 3 ", "CHANNELS 3.7 ", 1), "CHANNELS declares"),
        "extra_rows": (good + good.rsplit("\n", 2)[-2] + "\n", "3 frames declared, 4 rows"),
    }
    for name, (text, match) in cases.items():
        with pytest.raises(ValueError, match=match):
            read_bvh(_write(tmp_path, text, f"{name}.bvh") if name != "channel" else _write(tmp_path, text))
    missing = good.replace("LeftLeg", "LeftKnob")
    with pytest.raises(ValueError, match="lacks joints.*left_knee"):
        bvh_motion(_write(tmp_path, missing, "missing.bvh"), 3, 10.0, sample_subject(0))
    with pytest.raises(FileNotFoundError):
        read_bvh(tmp_path / "absent.bvh")
    (tmp_path / "bom.bvh").write_text("\ufeff" + good, encoding="utf-8")
    assert read_bvh(tmp_path / "bom.bvh").motion.shape[0] == 3  # had been refused at "HIERARCHY"
    (tmp_path / "latin1.bvh").write_bytes(good.replace("LeftLeg", "Ünterarm").encode("latin-1"))
    with pytest.raises(ValueError, match="UTF-8"):  # had been read as '\ufffdnterarm'
        read_bvh(tmp_path / "latin1.bvh")
    for frames, fps in ((0, 10.0), (3, 0.0), (3, math.nan), (3, -50.0)):
        with pytest.raises(ValueError, match="frames" if frames < 1 else "fps"):
            bvh_motion(_write(tmp_path, good, "ok.bvh"), frames, fps, sample_subject(0))


@pytest.fixture(scope="module")
def figure8():
    path = data_path("mocap", "walk_figure8.bvh")
    return path, bvh_motion(path, 221, 25.0, sample_subject(0))


def test_real_file_parses(figure8):
    path, _ = figure8
    bvh = read_bvh(path)
    assert bvh.motion.shape[0] == 1064 and abs(bvh.fps - 120.0) < 0.01
    assert "LeftUpLeg" in bvh.names and "RightForeArm" in bvh.names


def test_real_walk_is_continuous_and_on_the_floor(figure8):
    _, motion = figure8
    j = motion.joints
    assert j.shape == (221, len(body.JOINT_NAMES), 3)  # 1064 frames at 120 Hz = 8.86 s = 221 frames at 25 Hz
    assert 0.85 < motion.scale < 1.05  # units guessed as inches: legs 32.3 in = 0.82 m
    speed = (j[1:] - j[:-1]).norm(dim=-1) * 25  # (T-1, J) m/s
    assert speed.max() < 8.0  # no jumps: feet swing at ~5 m/s at most in a walk
    pelvis_speed = speed[:, body.JOINT_NAMES.index("pelvis")]
    assert 0.5 < pelvis_speed.mean() < 2.0
    lows = torch.stack([torch.minimum(h[:, 2] - rh, t[:, 2] - rt) for h, t, rh, rt in
                        (foot_spheres(j[:, body.JOINT_NAMES.index(f"{s}_ankle")], motion.toes[:, k], motion.scale)
                         for k, s in enumerate(("left", "right")))]).amin(0)  # (T,) lower foot's sole
    assert ((lows > -0.03) & (lows < 0.06)).float().mean() > 0.95  # feet stay near the floor
    head = j[:, body.JOINT_NAMES.index("head_top"), 2]
    assert (head > 1.4).all() and (head < 1.9).all()


def test_real_walk_spans_the_figure_eight(figure8):
    _, motion = figure8
    xy = motion.joints[:, body.JOINT_NAMES.index("pelvis"), :2]
    centred = xy - xy.mean(0)
    spread = torch.linalg.eigvalsh(centred.T @ centred / len(xy)).sqrt()  # (2,) std along short, long axes
    assert spread[1] > 1.2 and spread[0] > 0.4  # ~6 m by ~2.3 m
    path_m = (xy[1:] - xy[:-1]).norm(dim=-1).sum()
    assert path_m > 9.0
    # A figure eight turns both ways, more than half a turn each.
    vel = xy[4:] - xy[:-4]
    heading = torch.atan2(vel[:, 1], vel[:, 0])
    turn = torch.remainder(heading[1:] - heading[:-1] + math.pi, 2 * math.pi) - math.pi
    assert turn.clamp_min(0).sum() > math.pi and (-turn).clamp_min(0).sum() > math.pi


def test_real_walk_resamples_the_file(figure8):
    path, motion = figure8
    bvh = read_bvh(path)
    pos, _ = forward_kinematics(bvh)
    # Output frame 5 is at 0.2 s = file frame 24 exactly; compare rigid-invariant knee-ankle lengths.
    knee, ankle = bvh.names.index("LeftLeg"), bvh.names.index("LeftFoot")
    file_len = (pos[24, knee] - pos[24, ankle]).norm() * 0.0254
    ours = (motion.joints[5, body.JOINT_NAMES.index("left_knee")] - motion.joints[5, body.JOINT_NAMES.index(
        "left_ankle")]).norm()
    assert abs(float(ours - file_len)) < 1e-6


def test_real_walk_loops_when_longer(figure8):
    path, _ = figure8
    motion = bvh_motion(path, 400, 25.0, sample_subject(0))
    speed = (motion.joints[1:] - motion.joints[:-1]).norm(dim=-1) * 25
    assert motion.joints.shape[0] == 400 and speed.max() < 10.0


def test_capture_from_bvh(figure8):
    path, _ = figure8
    cap = make_capture(frames=3, views=2, size=(60, 80), motion=path, background_frames=0)
    assert cap.joints.shape == (3, len(body.JOINT_NAMES), 3)
    assert cap.true_masks([0, 1, 2]).any((-1, -2)).all()  # the person is seen in every view
