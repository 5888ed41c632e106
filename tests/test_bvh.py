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
    with pytest.raises(ValueError, match=r"bvh_units: .* 2.18 m read as 'in': no person's"):
        bvh_motion(path, 3, 10.0, sub, units="in")  # a 4.4 m person had been rendered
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


# A CMU-style hierarchy: the joint names of the common BVH conversion of the CMU database and its bone lengths in
# its unit, 1/0.45 inch (thigh 7.1, shin 7.3: 0.81 m of leg; lower back, upper back, thorax 2.06, 2.06, 2.04).
_CMU = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT LHipJoint
  {
    OFFSET 0 0 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT LeftUpLeg
    {
      OFFSET 1.6 -1.8 0.8
      CHANNELS 3 Zrotation Yrotation Xrotation
      JOINT LeftLeg
      {
        OFFSET 0 -7.1 0
        CHANNELS 3 Zrotation Yrotation Xrotation
        JOINT LeftFoot
        {
          OFFSET 0 -7.3 0
          CHANNELS 3 Zrotation Yrotation Xrotation
          JOINT LeftToeBase
          {
            OFFSET 0 -0.4 2.1
            CHANNELS 3 Zrotation Yrotation Xrotation
            End Site
            {
              OFFSET 0 0 1.0
            }
          }
        }
      }
    }
  }
{RIGHT_LEG}
  JOINT LowerBack
  {
    OFFSET 0 0 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT Spine
    {
      OFFSET 0 2.06 0
      CHANNELS 3 Zrotation Yrotation Xrotation
      JOINT Spine1
      {
        OFFSET 0 2.06 0
        CHANNELS 3 Zrotation Yrotation Xrotation
        JOINT Neck
        {
          OFFSET 0 2.04 0
          CHANNELS 3 Zrotation Yrotation Xrotation
          JOINT Neck1
          {
            OFFSET 0 1.75 0
            CHANNELS 3 Zrotation Yrotation Xrotation
            JOINT Head
            {
              OFFSET 0 1.76 0
              CHANNELS 3 Zrotation Yrotation Xrotation
              End Site
              {
                OFFSET 0 1.77 0
              }
            }
          }
        }
        JOINT LeftShoulder
        {
          OFFSET 0 2.04 0
          CHANNELS 3 Zrotation Yrotation Xrotation
          JOINT LeftArm
          {
            OFFSET 3.2 0 0
            CHANNELS 3 Zrotation Yrotation Xrotation
            JOINT LeftForeArm
            {
              OFFSET 5.3 0 0
              CHANNELS 3 Zrotation Yrotation Xrotation
              JOINT LeftHand
              {
                OFFSET 4.6 0 0
                CHANNELS 3 Zrotation Yrotation Xrotation
                End Site
                {
                  OFFSET 1.2 0 0
                }
              }
            }
          }
        }
{RIGHT_ARM}
      }
    }
  }
}
MOTION
Frames: 4
Frame Time: 0.0083333
{ROWS}
"""


def _cmu_bvh(rename: dict[str, str] | None = None) -> str:
    head, rest = _CMU.split("{RIGHT_LEG}")
    left_leg = head[head.index("  JOINT LHipJoint"):]
    body_, tail = rest.split("{RIGHT_ARM}")
    left_arm = body_[body_.index("        JOINT LeftShoulder"):]
    right_leg = left_leg.replace("LHipJoint", "RHipJoint").replace("Left", "Right").replace("OFFSET 1.6", "OFFSET -1.6")
    right_arm = (left_arm.replace("Left", "Right").replace("OFFSET 3.2", "OFFSET -3.2")
                 .replace("OFFSET 5.3", "OFFSET -5.3").replace("OFFSET 4.6", "OFFSET -4.6")
                 .replace("OFFSET 1.2", "OFFSET -1.2"))
    text = _CMU.replace("{RIGHT_LEG}", right_leg.rstrip("\n")).replace("{RIGHT_ARM}", right_arm.rstrip("\n"))
    channels = text.split("MOTION")[0].count("CHANNELS 3") * 3 + 6
    rows = [[0.0, 16.5, 2.0 * f] + [0.0] * (channels - 3) for f in range(4)]
    text = text.replace("{ROWS}", "\n".join(" ".join(f"{v:g}" for v in r) for r in rows))
    for old, new in (rename or {}).items():
        text = text.replace(f"JOINT {old}\n", f"JOINT {new}\n")
    return text


def _height_m(joints: torch.Tensor) -> float:
    """Head top above the floor (z = 0 on the rendered capture), metres, median over frames."""
    return float(joints[:, body.JOINT_NAMES.index("head_top"), 2].median())


def test_cmu_naming_and_unit_render_a_person_of_adult_height(tmp_path):
    path = _write(tmp_path, _cmu_bvh(), "12_01.bvh")
    cap = make_capture(frames=4, views=2, size=(60, 80), motion=path, background_frames=0)
    assert 1.5 <= _height_m(cap.joints) <= 2.0  # the guessed unit is CMU's (inches would make a 0.7 m person)
    explicit = make_capture(frames=4, views=2, size=(60, 80), motion=path, background_frames=0, bvh_units="cmu")
    torch.testing.assert_close(explicit.joints, cap.joints)
    with pytest.raises(ValueError, match="bvh_units"):
        make_capture(frames=4, views=2, size=(60, 80), motion=path, background_frames=0, bvh_units="in")


@pytest.mark.parametrize("style", ["mixamo", "suffix", "poser"])
def test_other_namings_map_to_the_same_person(tmp_path, style):
    names = ("LeftUpLeg", "LeftLeg", "LeftFoot", "LeftArm", "LeftForeArm", "LeftHand", "Hips", "Head", "Neck")
    sides = [(n, n.replace("Left", "Right")) for n in names[:6]]
    if style == "mixamo":
        rename = {n: f"mixamorig:{n}" for pair in sides for n in pair} | {n: f"mixamorig:{n}" for n in names[6:]}
    elif style == "suffix":
        parts = ("Thigh", "Calf", "Foot", "UpperArm", "LowerArm", "Hand")
        rename = {left: f"{p}_L" for (left, _), p in zip(sides, parts, strict=True)}
        rename |= {right: f"{p}_R" for (_, right), p in zip(sides, parts, strict=True)}
        rename["Hips"] = "pelvis"
    else:
        parts = ("Thigh", "Shin", "Foot", "Shldr", "ForeArm", "Hand")
        rename = {left: f"l{p}" for (left, _), p in zip(sides, parts, strict=True)}
        rename |= {right: f"r{p}" for (_, right), p in zip(sides, parts, strict=True)}
    want = bvh_motion(_write(tmp_path, _cmu_bvh(), "cmu.bvh"), 4, 30.0, sample_subject(0)).joints
    got = bvh_motion(_write(tmp_path, _cmu_bvh(rename), f"{style}.bvh"), 4, 30.0, sample_subject(0)).joints
    torch.testing.assert_close(got, want)


def test_unknown_naming_lists_the_joints_needed_and_joint_map_fixes_it(tmp_path):
    rename = {"LeftLeg": "KneeBoneA", "RightLeg": "KneeBoneB"}
    path = _write(tmp_path, _cmu_bvh(rename), "odd.bvh")
    with pytest.raises(ValueError, match=r"lacks joints for \['left_knee', 'right_knee'\]\. limbtorch needs "
                                         r"\['pelvis', 'head', 'left_hip'.*joint_map="):
        bvh_motion(path, 4, 30.0, sample_subject(0))
    mapped = bvh_motion(path, 4, 30.0, sample_subject(0), joint_map={"left_knee": "KneeBoneA",
                                                                     "right_knee": "KneeBoneB"})
    want = bvh_motion(_write(tmp_path, _cmu_bvh(), "cmu.bvh"), 4, 30.0, sample_subject(0))
    torch.testing.assert_close(mapped.joints, want.joints)
    with pytest.raises(ValueError, match="joint_map: 'left_knee' -> 'Knee': the BVH file has no joint 'Knee'"):
        bvh_motion(path, 4, 30.0, sample_subject(0), joint_map={"left_knee": "Knee"})
    with pytest.raises(ValueError, match="joint_map: unknown joint 'left_toe'"):
        bvh_motion(path, 4, 30.0, sample_subject(0), joint_map={"left_toe": "KneeBoneA"})
