"""BVH motion capture: parser, forward kinematics, and retargeting onto limbtorch's skeleton.

``read_bvh`` parses the hierarchy (joints, offsets, channels, end sites) and the motion block, raising
ValueError with the line number for anything malformed. ``forward_kinematics`` turns channel values into
world positions and rotations of every node (frames at once, a loop over the hierarchy). ``bvh_motion`` maps
the file's joints onto ``limbtorch.body.JOINT_NAMES`` (common naming schemes), converts units to metres (guessed
from the leg length unless given), turns the file's up axis into +z, centres the walk on the origin, puts the
feet on the floor and resamples to the capture's frame rate.

References:
    M. Meredith, S. Maddock, "Motion capture file formats explained" (2001): the BVH format, rotation order as
    listed in CHANNELS, child = parent * translate(offset) * rotations.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from limbtorch import body
from limbtorch._check import check_count, check_positive
from limbtorch.synthetic.motion import Motion
from limbtorch.synthetic.subject import Subject, foot_spheres, place_head

__all__ = ["Bvh", "NEEDED_JOINTS", "UNITS_M", "bvh_motion", "forward_kinematics", "read_bvh"]

UNITS_M = {"m": 1.0, "cm": 0.01, "mm": 0.001, "in": 0.0254, "ft": 0.3048, "cmu": 0.0254 / 0.45}
"""Metres per BVH file unit. "cmu": the CMU motion capture database's unit, 1/0.45 inch (its ASF files' ``length
0.45``; the common BVH conversions of the database keep it)."""
_CHANNELS = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_NOMINAL_LEG_M = 0.86  # hip -> knee -> ankle of the nominal 1.75 m adult
_LEG_RANGE_M = (0.55, 1.25)  # hip -> knee -> ankle of people from a child to a very tall adult
# Our joint -> the BVH names' bases (lower case, separators dropped, side taken off; first found wins): CMU and
# Motionbuilder (LeftUpLeg), Mixamo (mixamorig:LeftUpLeg), UpperArm_L / thigh_l / upper_arm.L, Poser (lThigh).
_BASES: dict[str, tuple[str, ...]] = {
    "pelvis": ("hips", "hip", "pelvis", "root"),
    "hip": ("upleg", "thigh", "hip", "upperleg"),
    "knee": ("leg", "shin", "knee", "lowerleg", "calf"),
    "ankle": ("foot", "ankle"),
    "shoulder": ("arm", "uparm", "upperarm", "shldr", "shoulder"),  # last: CMU's LeftShoulder is the clavicle
    "elbow": ("forearm", "lowerarm", "elbow"),
    "wrist": ("hand", "wrist"),
    "head": ("head",),
    "neck": ("neck", "neck1", "neck01", "lowerneck"),
}
_SIDED = ("hip", "knee", "ankle", "shoulder", "elbow", "wrist")
NEEDED_JOINTS: tuple[str, ...] = ("pelvis", "head", *(f"{side}_{j}" for side in ("left", "right") for j in _SIDED))
"""The joints a BVH file must have (``neck`` is optional: the shoulders' midpoint stands in)."""


@dataclass(frozen=True)
class Bvh:
    """A parsed BVH file.

    names: node names in file order (end sites are named ``<parent>_end``). parents: parent index per node (-1
    for the root). offsets: (N, 3) float64 rest offsets from the parent, file units. channels: per node, its
    channel names in order. column: per node, the index of its first channel in a motion row. motion: (F, C)
    float64 channel values (rotations in degrees). frame_time: seconds per frame.
    """

    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: Tensor
    channels: tuple[tuple[str, ...], ...]
    column: tuple[int, ...]
    motion: Tensor
    frame_time: float

    @property
    def fps(self) -> float:
        """Frames per second of the motion."""
        return 1.0 / self.frame_time


def _floats(parts: list[str], n: int, what: str, where: str) -> list[float]:
    if len(parts) != n:
        raise ValueError(f"{where}: expected {n} numbers for {what}, got {len(parts)}")
    try:
        values = [float(x) for x in parts]
    except ValueError as err:
        raise ValueError(f"{where}: {what} is not numeric: {' '.join(parts)}") from err
    if not all(math.isfinite(x) for x in values):  # float() reads "nan" and "inf"
        raise ValueError(f"{where}: {what} is not finite: {' '.join(parts)}")
    return values


def read_bvh(path: str | Path) -> Bvh:
    """Parse a BVH file; raises ValueError naming the path and line of whatever is malformed."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"motion: BVH file not found: {path}")
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()  # a byte-order mark is not part of HIERARCHY
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not UTF-8 text ({err})") from err
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    stack: list[int] = []
    ends: set[int] = set()
    pending: int | None = None
    k = 0
    while k < len(lines) and not lines[k].strip():
        k += 1
    if k >= len(lines) or lines[k].strip() != "HIERARCHY":
        raise ValueError(f"{path}:{k + 1}: expected 'HIERARCHY' at the start of a BVH file")
    k += 1
    while k < len(lines):
        where = f"{path}:{k + 1}"
        tok = lines[k].split()
        k += 1
        if not tok:
            continue
        key = tok[0]
        if key in ("ROOT", "JOINT", "End"):
            if key == "ROOT" and names:
                raise ValueError(f"{where}: a second ROOT (one skeleton per file is supported)")
            if key != "ROOT" and not stack:
                raise ValueError(f"{where}: {key} outside of any joint")
            name = f"{names[stack[-1]]}_end" if key == "End" else " ".join(tok[1:])
            if not name:
                raise ValueError(f"{where}: {key} without a name")
            names.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append(())
            pending = len(names) - 1
            if key == "End":
                ends.add(pending)
        elif key == "{":
            if pending is None:
                raise ValueError(f"{where}: '{{' without a joint")
            stack.append(pending)
            pending = None
        elif key == "}":
            if not stack:
                raise ValueError(f"{where}: unbalanced '}}'")
            stack.pop()
        elif key == "OFFSET":
            if not stack:
                raise ValueError(f"{where}: OFFSET outside of any joint")
            offsets[stack[-1]] = _floats(tok[1:], 3, "OFFSET", where)
        elif key == "CHANNELS":
            if not stack or stack[-1] in ends:
                raise ValueError(f"{where}: CHANNELS outside of a joint (or inside an End Site)")
            n = _floats(tok[1:2], 1, "the channel count", where)[0]
            chans = tuple(tok[2:])
            if n != int(n) or len(chans) != int(n):
                raise ValueError(f"{where}: CHANNELS declares {int(n)} channels but lists {len(chans)}")
            unknown = [c for c in chans if c not in _CHANNELS]
            if unknown:
                raise ValueError(f"{where}: unknown channels {unknown}; expected some of {_CHANNELS}")
            channels[stack[-1]] = chans
        elif key == "MOTION":
            break
        else:
            raise ValueError(f"{where}: unexpected {key!r} in the hierarchy")
    else:
        raise ValueError(f"{path}: truncated: no MOTION section")
    if stack or not names:
        raise ValueError(f"{path}:{k}: the hierarchy is incomplete (unclosed joints or no ROOT)")
    motion, frame_time = _read_motion(lines, k, path, sum(len(c) for c in channels))
    column, total = [], 0
    for c in channels:
        column.append(total)
        total += len(c)
    return Bvh(tuple(names), tuple(parents), torch.tensor(offsets, dtype=torch.float64), tuple(channels),
               tuple(column), motion, frame_time)


def _read_motion(lines: list[str], k: int, path: Path, width: int) -> tuple[Tensor, float]:
    def header(i: int, label: str) -> str:
        if i >= len(lines) or not lines[i].strip().startswith(label):
            raise ValueError(f"{path}:{i + 1}: expected '{label}' after MOTION")
        return lines[i].split(":", 1)[1]

    try:
        frames = int(header(k, "Frames:"))
        frame_time = float(header(k + 1, "Frame Time:"))
    except ValueError as err:
        if "expected" in str(err):
            raise
        raise ValueError(f"{path}:{k + 1}: malformed Frames / Frame Time line") from err
    if frames < 1 or not 0 < frame_time < math.inf:
        raise ValueError(f"{path}:{k + 1}: expected Frames >= 1 and a finite Frame Time > 0, got {frames}, "
                         f"{frame_time}")
    rows = [(i, ln) for i, ln in enumerate(lines[k + 2:], start=k + 3) if ln.strip()]
    if len(rows) != frames:
        if len(rows) < frames:
            raise ValueError(f"{path}:{len(lines)}: truncated: {frames} frames declared, {len(rows)} present")
        raise ValueError(f"{path}:{rows[frames][0]}: {frames} frames declared, {len(rows)} rows present")
    data = []
    for i, ln in rows[:frames]:
        data.append(_floats(ln.split(), width, f"a motion row of {width} channels", f"{path}:{i}"))
    return torch.tensor(data, dtype=torch.float64), frame_time


def _axis_rotation(axis: str, deg: Tensor) -> Tensor:
    """(F, 3, 3) rotation about the x, y or z axis by ``deg`` degrees."""
    a = torch.deg2rad(deg)
    c, s = a.cos(), a.sin()
    one, zero = torch.ones_like(a), torch.zeros_like(a)
    rows = {"X": ((one, zero, zero), (zero, c, -s), (zero, s, c)),
            "Y": ((c, zero, s), (zero, one, zero), (-s, zero, c)),
            "Z": ((c, -s, zero), (s, c, zero), (zero, zero, one))}[axis]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def forward_kinematics(bvh: Bvh) -> tuple[Tensor, Tensor]:
    """World positions (F, N, 3) and rotations (F, N, 3, 3) of every node, file units and axes."""
    f = bvh.motion.shape[0]
    pos: list[Tensor] = []
    rot: list[Tensor] = []
    eye = torch.eye(3, dtype=torch.float64).expand(f, 3, 3)
    for j, parent in enumerate(bvh.parents):  # the hierarchy, parents before children
        trans = bvh.offsets[j].expand(f, 3).clone()
        local = eye
        for c, name in enumerate(bvh.channels[j]):
            values = bvh.motion[:, bvh.column[j] + c]
            axis = "XYZ".index(name[0])
            if name.endswith("position"):
                trans[:, axis] = values
            else:
                local = local @ _axis_rotation(name[0], values)
        if parent < 0:
            pos.append(trans)
            rot.append(local)
        else:
            pos.append(pos[parent] + (rot[parent] @ trans[..., None])[..., 0])
            rot.append(rot[parent] @ local)
    return torch.stack(pos, 1), torch.stack(rot, 1)


def _side_and_base(name: str) -> tuple[str | None, str]:
    """("left" | "right" | None, base) of a BVH joint name: namespace (``mixamorig:``) dropped, the side read from
    a Left/Right prefix, an ``L_``/``_L``/``.L`` affix or a Poser-style ``lThigh``, the rest lower case without
    separators."""
    bare = re.split(r"[:|]", name)[-1]
    low = bare.lower()
    side, rest = None, low
    for word in ("left", "right"):
        if low.startswith(word) and len(low) > len(word):
            side, rest = word, low[len(word):]
        elif re.search(rf"[_.\- ]{word}$", low):
            side, rest = word, low[: -len(word) - 1]
    if side is None:
        affix = re.fullmatch(r"([lr])[_.\- ](.+)", low) or re.fullmatch(r"(.+)[_.\- ]([lr])", low)
        camel = re.fullmatch(r"([lr])([A-Z].*)", bare)
        if affix:
            letter, rest = (affix.group(1), affix.group(2)) if len(affix.group(1)) == 1 else (affix.group(2),
                                                                                               affix.group(1))
            side = "left" if letter == "l" else "right"
        elif camel:
            side, rest = ("left" if camel.group(1) == "l" else "right"), camel.group(2).lower()
    return side, re.sub(r"[_.\- ]", "", rest)


def _map_joints(bvh: Bvh, joint_map: Mapping[str, str] | None = None) -> dict[str, int]:
    """Node index of each of our joints (``NEEDED_JOINTS`` and, when found, the neck): ``joint_map`` first
    (our name -> the file's), then the naming conventions of ``_BASES``."""
    table: dict[tuple[str | None, str], int] = {}
    for i, name in enumerate(bvh.names):
        if not name.endswith("_end"):
            table.setdefault(_side_and_base(name), i)
    found: dict[str, int | None] = {}
    for joint in (*NEEDED_JOINTS, "neck"):
        side, kind = (joint.split("_", 1) if "_" in joint else (None, joint))
        found[joint] = next((table[(side, base)] for base in _BASES[kind] if (side, base) in table), None)
    if found["pelvis"] is None and bvh.parents:
        found["pelvis"] = 0
    if joint_map is not None:
        if not isinstance(joint_map, Mapping):
            raise TypeError(f"joint_map: expected a dict of our joint name -> the file's, got "
                            f"{type(joint_map).__name__}")
        index = {n: i for i, n in enumerate(bvh.names)}
        for ours, theirs in joint_map.items():
            if ours not in found:
                raise ValueError(f"joint_map: unknown joint {ours!r}; expected some of {[*NEEDED_JOINTS, 'neck']}")
            if theirs not in index:
                raise ValueError(f"joint_map: {ours!r} -> {theirs!r}: the BVH file has no joint {theirs!r}")
            found[ours] = index[theirs]
    missing = [k for k, v in found.items() if v is None and k != "neck"]
    if missing:
        raise ValueError(
            f"motion: the BVH hierarchy lacks joints for {missing}. limbtorch needs {list(NEEDED_JOINTS)} (neck "
            "optional), named as CMU/Motionbuilder (Hips, LeftUpLeg, LeftLeg, LeftFoot, LeftArm, LeftForeArm, "
            "LeftHand, Head), Mixamo (mixamorig:LeftUpLeg ...), UpperArm_L / thigh_l style or Poser (lThigh ...); "
            f"pass joint_map={{'left_knee': '<its name>', ...}} (bvh_joint_map= of make_capture). The file has "
            f"{[n for n in bvh.names if not n.endswith('_end')]}")
    return {k: v for k, v in found.items() if v is not None}


def _deepest_end(bvh: Bvh, start: int) -> int:
    """Index of the end site farthest (in hierarchy steps) below node ``start`` (the toe tip below an ankle)."""
    best, best_depth = start, 0
    for i in range(len(bvh.names)):
        depth, j = 0, i
        while j >= 0 and j != start:
            j, depth = bvh.parents[j], depth + 1
        if j == start and depth > best_depth and not any(p == i for p in bvh.parents):
            best, best_depth = i, depth
    return best


def _rest_positions(bvh: Bvh) -> Tensor:
    pos: list[Tensor] = []
    for j, parent in enumerate(bvh.parents):
        pos.append(bvh.offsets[j] if parent < 0 else pos[parent] + bvh.offsets[j])
    return torch.stack(pos)  # (N, 3)


def _axes(bvh: Bvh, idx: dict[str, int], toes: tuple[int, int]) -> Tensor:
    """(3, 3) rotation taking file coordinates to ours (z up; the file's forward to -y... any horizontal)."""
    rest = _rest_positions(bvh)
    up = rest[idx["head"]] - rest[idx["pelvis"]]
    fwd = (rest[toes[0]] - rest[idx["left_ankle"]]) + (rest[toes[1]] - rest[idx["right_ankle"]])

    def snap(v: Tensor) -> Tensor:
        out = torch.zeros(3, dtype=torch.float64)
        k = int(v.abs().argmax())
        out[k] = math.copysign(1.0, float(v[k]))
        return out

    e_up = snap(up)
    fwd = fwd - (fwd @ e_up) * e_up
    if fwd.norm() < 1e-9:
        raise ValueError("motion: cannot tell the BVH file's forward direction from its feet")
    e_fwd = snap(fwd)
    e_left = torch.linalg.cross(e_up, e_fwd)
    return torch.stack([-e_left, e_fwd, e_up])  # rows: our x (right of forward), y (forward), z (up)


def bvh_motion(path: str | Path, frames: int, fps: float, subject: Subject, *, units: str | None = None,
               joint_map: Mapping[str, str] | None = None) -> Motion:
    """Motion from a BVH file on limbtorch's skeleton, in metres, on our floor, at ``fps``.

    Args:
        path: the BVH file.
        frames: frames T wanted; a shorter clip is looped with a 0.5 s cross-fade.
        fps: output frame rate, Hz (the file's frames are linearly interpolated).
        subject: head size for placing the head top and nose from the file's head joint.
        units: units of the file (``UNITS_M`` keys, "cmu" for the CMU database's 1/0.45 inch); None guesses them
            from the leg length (the unit that makes it nearest 0.86 m). Either way the leg must come out 0.55-1.25 m
            (a person), else ValueError naming ``bvh_units``: never a silently wrong person.
        joint_map: our joint name (``NEEDED_JOINTS``, "neck") -> the file's, for namings not recognised.

    Returns:
        ``Motion`` with joints (T, J, 3) and toe tips (T, 2, 3), float64 metres.
    """
    check_count(frames, "frames")
    check_positive(fps, "fps", "a positive finite frame rate")
    bvh = read_bvh(path)
    idx = _map_joints(bvh, joint_map)
    toes = (_deepest_end(bvh, idx["left_ankle"]), _deepest_end(bvh, idx["right_ankle"]))
    rest = _rest_positions(bvh)
    leg = sum(float((rest[idx[f"left_{b}"]] - rest[idx[f"left_{a}"]]).norm())
              for a, b in (("hip", "knee"), ("knee", "ankle")))
    if units is None:
        units = min(UNITS_M, key=lambda u: abs(math.log(max(leg, 1e-12) * UNITS_M[u] / _NOMINAL_LEG_M)))
    if units not in UNITS_M:
        raise ValueError(f"units: expected one of {sorted(UNITS_M)}, got {units!r}")
    unit = UNITS_M[units]
    if not _LEG_RANGE_M[0] <= leg * unit <= _LEG_RANGE_M[1]:
        raise ValueError(f"bvh_units: the file's leg (hip-knee-ankle) is {leg:.4g} file units, {leg * unit:.3g} m "
                         f"read as {units!r}: no person's ({_LEG_RANGE_M[0]}-{_LEG_RANGE_M[1]} m). Pass bvh_units= "
                         f"(units= of bvh_motion), one of {sorted(UNITS_M)}")
    scale = leg * unit / _NOMINAL_LEG_M
    axes = _axes(bvh, idx, toes)  # (3, 3)
    pos, rot = forward_kinematics(bvh)  # (F, N, 3), (F, N, 3, 3)
    pos = pos @ axes.T * unit  # (F, N, 3) ours, metres

    j = {k: pos[:, i] for k, i in idx.items()}
    neck = j["neck"] if "neck" in j else 0.5 * (pos[:, bvh.parents[idx["left_shoulder"]]]
                                               + pos[:, bvh.parents[idx["right_shoulder"]]])
    head_end = next((i for i, p in enumerate(bvh.parents) if p == idx["head"]), None)
    top_dir = (pos[:, head_end] if head_end is not None else j["head"]) - neck
    file_fwd = axes[1]  # the file's forward axis, in file coordinates
    face = (rot[:, idx["head"]] @ file_fwd) @ axes.T  # (F, 3) where the head faces, ours
    head_top, nose = place_head(neck, top_dir, face, subject, scale)
    named = {"head_top": head_top, "neck": neck, "nose": nose, **{k: v for k, v in j.items() if k not in
                                                                  ("head", "neck")}}
    joints = torch.stack([named[n] for n in body.JOINT_NAMES], 1)  # (F, J, 3)
    toe = torch.stack([pos[:, toes[0]], pos[:, toes[1]]], 1)  # (F, 2, 3)

    joints, toe = _resample(joints, toe, bvh.frame_time, int(frames), float(fps))
    lows = []
    for k, side in enumerate(("left", "right")):
        heel, tc, rh, rt = foot_spheres(joints[:, body.JOINT_NAMES.index(f"{side}_ankle")], toe[:, k], scale)
        lows.append(torch.minimum(heel[:, 2] - rh, tc[:, 2] - rt))
    floor = torch.quantile(torch.stack(lows).amin(0), 0.05)
    centre = joints[:, body.JOINT_NAMES.index("pelvis"), :2]
    shift = torch.cat([-(centre.amin(0) + centre.amax(0)) / 2, -floor[None]])  # (3,)
    return Motion(joints=joints + shift, toes=toe + shift, fps=float(fps), scale=scale)


def _resample(joints: Tensor, toes: Tensor, frame_time: float, frames: int, fps: float) -> tuple[Tensor, Tensor]:
    """Linear resampling to ``fps``; beyond the clip, loop with a cross-fade of the clip's end into its start."""
    n = joints.shape[0]
    duration = (n - 1) * frame_time
    t = torch.arange(frames, dtype=torch.float64) / fps
    data = torch.cat([joints, toes], 1)  # (F, J + 2, 3)

    def at(time: Tensor) -> Tensor:
        x = (time / frame_time).clamp(0, n - 1)
        i = x.floor().long().clamp(max=n - 2) if n > 1 else x.long()
        w = (x - i)[:, None, None]
        return data[i] * (1 - w) + data[(i + 1).clamp(max=n - 1)] * w

    if t[-1] <= duration or duration == 0:
        out = at(t.clamp(max=duration))
    else:
        fade = min(0.5, duration / 4)
        period = duration - fade
        tau = torch.remainder(t, period)
        alpha = torch.where((t >= period) & (tau < fade), tau / fade, torch.ones_like(tau))[:, None, None]
        out = alpha * at(tau) + (1 - alpha) * at(tau + period)
    return out[:, : joints.shape[1]], out[:, joints.shape[1]:]
