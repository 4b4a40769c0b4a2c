"""Motion primitives: short keyframed movements that :mod:`.motions` chains into sequences.

Every primitive starts and ends in the neutral stance (standing, arms relaxed at the
sides, facing the camera, or turned by whole revolutions) and writes keyframes into a
:class:`~torchtrack.synth.keytrack.KeyTrack` (angles in degrees there). Randomness
(amplitudes, durations, sides, repetitions) comes from one seeded generator.

=====  ===================  ================================================================
class  primitive            what the person does
=====  ===================  ================================================================
D1     stand_idle           stands, looks left and right, slight sway of the trunk
D1     raise_arms_front     raises one or both arms forwards (80-150 deg), slowly, and lowers them
D1     raise_arms_side      raises one or both arms sideways (to 45-120 deg abduction), slowly
D1     bend_forward         bends forward at the hips and spine, arms hanging down, returns
D1     bend_side            leans the trunk to one side and back
D2     wave                 lifts one arm sideways, forearm up, waves 3-5 times
D2     arm_circles          circles one or both straight arms, 2-4 revolutions
D2     leg_raise_front      lifts one straight leg forwards (35-65 deg), once or twice
D2     leg_raise_side       lifts one leg sideways (20-40 deg), leaning slightly
D2     knee_lift            lifts the knees alternately to hip height
D2     squat                squats 1-3 times (knees 70-110 deg), arms forward
D3     kick_front           fast front kicks, chamber and extend, arms in guard
D3     jumping_jack         3-6 jumping jacks (arms overhead, legs apart, small jumps)
D3     punching             4-8 fast punches, alternating arms, with trunk rotation
D3     jump                 crouch, jump 12-25 cm high with an arm swing, land and absorb
D4     sit_down             sits down on a box behind (thighs about horizontal), sits, stands up
D4     walk_circle          walks one circle of radius 0.35-0.5 m, facing away half the time
D4     rotate_in_place      turns on the spot by a full turn, or half a turn and back, stepping
D4     face_away            turns away from the camera, moves the arms or bends, turns back
=====  ===================  ================================================================
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from ..body import skeleton as sk
from .keytrack import CHANNELS, KeyTrack

CLASS_DESCRIPTIONS = {
    "D1": "easy: standing, slow arm raises, bending",
    "D2": "simple arm and leg motions: waving, arm circles, leg raises, squats",
    "D3": "fast: kicking, jumping jack, punching, jumping",
    "D4": "very hard: sitting down and standing up, walking in a circle, rotating in place, facing away",
}


class Rand:
    """Seeded helpers: uniform draws, durations scaled by the take's speed, sides."""

    def __init__(self, rng: np.random.Generator, speed: float):
        self.rng, self.speed = rng, speed

    def u(self, lo: float, hi: float) -> float:
        return float(self.rng.uniform(lo, hi))

    def n(self, lo: int, hi: int) -> int:
        """Integer in [lo, hi] inclusive."""
        return int(self.rng.integers(lo, hi + 1))

    def dur(self, lo: float, hi: float) -> float:
        """A duration in [lo, hi] seconds times the take's speed factor."""
        return self.u(lo, hi) * self.speed

    def side(self) -> str:
        return "l" if self.rng.random() < 0.5 else "r"

    def sign(self) -> float:
        return 1.0 if self.rng.random() < 0.5 else -1.0

    def sides(self, both_prob: float = 0.4) -> tuple[str, ...]:
        return ("l", "r") if self.rng.random() < both_prob else (self.side(),)


def _other(side: str) -> str:
    return "r" if side == "l" else "l"


def arm(sides, flex=None, abduct=None, twist=None, elbow=None, wrist=None) -> dict[str, float]:
    """Degrees for the arm DoF of the given sides (None = unchanged)."""
    out = {}
    for s in sides:
        for name, v in (("shoulder_%s_flex", flex), ("shoulder_%s_abduct", abduct),
                        ("shoulder_%s_twist", twist), ("elbow_%s_flex", elbow), ("wrist_%s_flex", wrist)):
            if v is not None:
                out[name % s] = v
    return out


def leg(sides, flex=None, abduct=None, twist=None, knee=None, ankle=None) -> dict[str, float]:
    out = {}
    for s in sides:
        for name, v in (("hip_%s_flex", flex), ("hip_%s_abduct", abduct), ("hip_%s_twist", twist),
                        ("knee_%s_flex", knee), ("ankle_%s_flex", ankle)):
            if v is not None:
                out[name % s] = v
    return out


def stance(side: str) -> dict[str, float]:
    """Anchor weights: the foot ``side`` carries the body."""
    return {f"anchor_{side}": 1.0, f"anchor_{_other(side)}": 0.0}


def flat_feet_ankle(knee: float, hip: float, pitch: float) -> float:
    """Ankle flexion (deg) that keeps the foot flat: the shank leans forward by knee - (hip - pitch)."""
    return knee - (hip - pitch)


# ------------------------------------------------------------------------------------ D1
def stand_idle(k: KeyTrack, r: Rand) -> None:
    s = r.sign()
    k.key(r.dur(1.0, 1.6), "stand_idle", head_turn=s * r.u(15, 35), head_flex=r.u(-5, 10),
          spine_lateral=s * r.u(1, 4))
    k.key(r.dur(1.4, 2.2), "stand_idle", head_turn=-s * r.u(15, 35), spine_lateral=-s * r.u(1, 4))
    k.home(r.dur(1.0, 1.5), "stand_idle")


def raise_arms_front(k: KeyTrack, r: Rand) -> None:
    sides = r.sides()
    k.key(r.dur(1.4, 2.2), "raise_arms_front", **arm(sides, flex=r.u(80, 150), abduct=r.u(-34, -24),
                                                     elbow=r.u(0, 12)))
    k.hold(r.dur(0.4, 1.0), "raise_arms_front")
    k.home(r.dur(1.4, 2.2), "raise_arms_front")


def raise_arms_side(k: KeyTrack, r: Rand) -> None:
    sides = r.sides()
    k.key(r.dur(1.4, 2.2), "raise_arms_side", **arm(sides, abduct=r.u(45, 120), elbow=r.u(0, 10),
                                                    flex=r.u(0, 15)))
    k.hold(r.dur(0.4, 1.0), "raise_arms_side")
    k.home(r.dur(1.4, 2.2), "raise_arms_side")


def bend_forward(k: KeyTrack, r: Rand) -> None:
    p, s = r.u(20, 40), r.u(15, 35)
    # legs stay vertical (hip flexion cancels the pelvis pitch), arms hang straight down
    k.key(r.dur(1.6, 2.4), "bend_forward", root_pitch=p, spine_flex=s, head_flex=r.u(-15, 0),
          **leg("lr", flex=p), **arm("lr", flex=p + s, abduct=-30, elbow=5))
    k.hold(r.dur(0.3, 0.9), "bend_forward")
    k.home(r.dur(1.6, 2.4), "bend_forward")


def bend_side(k: KeyTrack, r: Rand) -> None:
    s = r.sign()
    lean_to = "l" if s > 0 else "r"  # positive spine_lateral leans to the body's left (+X)
    k.key(r.dur(1.4, 2.0), "bend_side", spine_lateral=s * r.u(15, 32), head_flex=r.u(-5, 5),
          **arm((_other(lean_to),), abduct=r.u(0, 30)))
    k.hold(r.dur(0.3, 0.8), "bend_side")
    k.home(r.dur(1.4, 2.0), "bend_side")


# ------------------------------------------------------------------------------------ D2
def wave(k: KeyTrack, r: Rand) -> None:
    s = (r.side(),)
    # upper arm out to the side, twisted so that the elbow hinge swings the forearm in the frontal plane
    k.key(r.dur(0.6, 0.9), "wave", **arm(s, abduct=r.u(55, 85), twist=-78, elbow=90, flex=r.u(0, 15)))
    lo, hi = r.u(50, 70), r.u(100, 125)
    for _ in range(r.n(3, 5)):
        k.key(r.dur(0.25, 0.35), "wave", **arm(s, elbow=hi))
        k.key(r.dur(0.25, 0.35), "wave", **arm(s, elbow=lo))
    k.key(r.dur(0.2, 0.3), "wave", **arm(s, elbow=90))
    k.home(r.dur(0.7, 1.0), "wave")


def arm_circles(k: KeyTrack, r: Rand) -> None:
    sides = r.sides(0.6)
    c, a, d = r.u(45, 70), r.u(20, 30), r.sign()
    period, steps = r.dur(0.9, 1.4), 8
    k.key(r.dur(0.6, 0.9), "arm_circles", **arm(sides, abduct=c + a, flex=0, elbow=0))
    for _ in range(r.n(2, 4)):
        for i in range(1, steps + 1):
            phi = 2 * math.pi * i / steps
            k.key(period / steps, "arm_circles", **arm(sides, abduct=c + a * math.cos(phi),
                                                       flex=d * a * math.sin(phi)))
    k.home(r.dur(0.7, 1.0), "arm_circles")


def leg_raise_front(k: KeyTrack, r: Rand) -> None:
    s = r.side()
    k.key(r.dur(0.3, 0.5), "leg_raise_front", **stance(_other(s)), **arm("lr", abduct=r.u(0, 20)))
    for _ in range(r.n(1, 2)):
        k.key(r.dur(0.8, 1.2), "leg_raise_front", **leg((s,), flex=r.u(35, 65), knee=r.u(0, 15), ankle=r.u(-10, 5)))
        k.hold(r.dur(0.3, 0.7), "leg_raise_front")
        k.key(r.dur(0.8, 1.2), "leg_raise_front", **leg((s,), flex=0, knee=3, ankle=0))
    k.home(r.dur(0.4, 0.6), "leg_raise_front")


def leg_raise_side(k: KeyTrack, r: Rand) -> None:
    s = r.side()
    lean = 1.0 if s == "r" else -1.0  # lean the trunk over the stance leg
    k.key(r.dur(0.3, 0.5), "leg_raise_side", **stance(_other(s)), **arm("lr", abduct=r.u(10, 35)))
    for _ in range(r.n(1, 2)):
        k.key(r.dur(0.8, 1.2), "leg_raise_side", spine_lateral=lean * r.u(4, 10),
              **leg((s,), abduct=r.u(20, 40), knee=r.u(0, 10)))
        k.hold(r.dur(0.3, 0.6), "leg_raise_side")
        k.key(r.dur(0.8, 1.2), "leg_raise_side", spine_lateral=0,
              **leg((s,), abduct=k.neutral_value(f"hip_{s}_abduct"), knee=3))
    k.home(r.dur(0.4, 0.6), "leg_raise_side")


def knee_lift(k: KeyTrack, r: Rand) -> None:
    s = r.side()
    for _ in range(r.n(2, 4)):
        k.key(r.dur(0.6, 0.9), "knee_lift", **stance(_other(s)),
              **leg((s,), flex=r.u(70, 100), knee=r.u(80, 110), ankle=r.u(0, 15)),
              **arm((_other(s),), flex=r.u(10, 30), elbow=r.u(40, 70)))
        k.key(r.dur(0.6, 0.9), "knee_lift", anchor_l=0.5, anchor_r=0.5, **leg((s,), flex=0, knee=3, ankle=0),
              **arm((_other(s),), flex=0, elbow=5))
        s = _other(s)
    k.home(r.dur(0.3, 0.5), "knee_lift")


def squat(k: KeyTrack, r: Rand) -> None:
    for _ in range(r.n(1, 3)):
        knee, pitch = r.u(70, 110), r.u(15, 30)
        ankle = max(r.u(15, 28), knee + pitch - 118.0)
        hip = knee - ankle + pitch
        k.key(r.dur(1.0, 1.4), "squat", root_pitch=pitch, spine_flex=r.u(0, 10),
              **leg("lr", flex=hip, knee=knee, ankle=ankle), **arm("lr", flex=r.u(60, 90), abduct=-25, elbow=5))
        k.hold(r.dur(0.2, 0.5), "squat")
        k.home(r.dur(1.0, 1.4), "squat")


# ------------------------------------------------------------------------------------ D3
def _guard() -> dict[str, float]:
    return arm("lr", flex=45, abduct=-8, elbow=100)


def kick_front(k: KeyTrack, r: Rand) -> None:
    s = r.side()
    k.key(r.dur(0.35, 0.5), "kick_front", **_guard())
    for _ in range(r.n(1, 3)):
        k.key(r.dur(0.25, 0.32), "kick_front", **stance(_other(s)), **leg((s,), flex=r.u(55, 70), knee=r.u(80, 100)))
        k.key(r.dur(0.2, 0.26), "kick_front", root_pitch=-r.u(0, 8),
              **leg((s,), flex=r.u(70, 95), knee=r.u(0, 10), ankle=-r.u(10, 30)))
        k.key(r.dur(0.2, 0.26), "kick_front", root_pitch=0, **leg((s,), flex=60, knee=90, ankle=0))
        k.key(r.dur(0.28, 0.36), "kick_front", anchor_l=0.5, anchor_r=0.5, **leg((s,), flex=0, knee=3))
        if r.rng.random() < 0.5:
            s = _other(s)
    k.home(r.dur(0.35, 0.5), "kick_front")


def jumping_jack(k: KeyTrack, r: Rand) -> None:
    half = r.dur(0.36, 0.5)
    up, legs, hop = r.u(110, 128), r.u(15, 25), r.u(0.04, 0.08)
    for _ in range(r.n(3, 6)):
        k.key(half / 2, "jumping_jack", lift=hop, **arm("lr", abduct=45, elbow=5), **leg("lr", abduct=legs / 2, knee=0))
        k.key(half / 2, "jumping_jack", lift=0.0, **arm("lr", abduct=up, elbow=5), **leg("lr", abduct=legs, knee=8))
        k.key(half / 2, "jumping_jack", lift=hop, **arm("lr", abduct=45), **leg("lr", abduct=legs / 2, knee=0))
        k.home(half / 2, "jumping_jack", **leg("lr", knee=8))
    k.home(r.dur(0.3, 0.5), "jumping_jack")


def punching(k: KeyTrack, r: Rand) -> None:
    s = r.side()
    k.key(r.dur(0.4, 0.6), "punching", **_guard(), **leg("lr", knee=8))
    for _ in range(r.n(4, 8)):
        twist = -1.0 if s == "l" else 1.0  # a left punch turns the shoulders to the right
        k.key(r.dur(0.22, 0.28), "punching", spine_twist=twist * r.u(10, 20),
              **arm((s,), flex=r.u(80, 95), abduct=-r.u(15, 25), elbow=r.u(5, 15)))
        k.key(r.dur(0.22, 0.3), "punching", spine_twist=0, **arm((s,), flex=45, abduct=-8, elbow=100))
        if r.rng.random() < 0.8:
            s = _other(s)
    k.home(r.dur(0.4, 0.6), "punching")


def jump(k: KeyTrack, r: Rand) -> None:
    for _ in range(r.n(1, 2)):
        knee, hip, pitch = r.u(55, 70), r.u(45, 60), r.u(15, 25)
        ankle = min(28.0, flat_feet_ankle(knee, hip, pitch))
        height = r.u(0.12, 0.25)
        flight = math.sqrt(2 * height / 9.81)  # time to the apex
        k.key(r.dur(0.45, 0.6), "jump", root_pitch=pitch, **leg("lr", flex=hip, knee=knee, ankle=ankle),
              **arm("lr", flex=-r.u(30, 45), elbow=10))
        k.key(0.22, "jump", root_pitch=5, lift=0.0, **leg("lr", flex=5, knee=3, ankle=-25),
              **arm("lr", flex=r.u(40, 60), elbow=5))
        k.key(flight, "jump", root_pitch=3, lift=height, **leg("lr", flex=15, knee=20, ankle=-10),
              **arm("lr", flex=r.u(100, 140)))
        k.key(flight, "jump", lift=0.0, root_pitch=8, **leg("lr", flex=12, knee=12, ankle=-15),
              **arm("lr", flex=70))
        k.key(0.25, "jump", root_pitch=pitch, **leg("lr", flex=hip, knee=knee, ankle=ankle), **arm("lr", flex=30))
        k.home(r.dur(0.5, 0.7), "jump")


# ------------------------------------------------------------------------------------ D4
def sit_down(k: KeyTrack, r: Rand, seat: dict[str, float]) -> None:
    thigh, pitch, ankle = seat["thigh"], seat["pitch"], seat["ankle"]
    hands = arm("lr", flex=r.u(25, 45), elbow=r.u(35, 60), abduct=-20)
    both = {"anchor_l": 0.5, "anchor_r": 0.5}
    # lowering: lean forward, hips back (the feet are anchored), then settle onto the seat
    k.key(r.dur(0.7, 0.9), "sit_down", root_pitch=35, spine_flex=10, **both,
          **leg("lr", flex=35 + 50, knee=65, ankle=flat_feet_ankle(65, 85, 35)), **hands)
    k.key(r.dur(0.6, 0.9), "sit_down", root_pitch=pitch, spine_flex=5,
          **leg("lr", flex=thigh + pitch, knee=thigh + ankle, ankle=ankle))
    k.hold(r.dur(0.4, 0.8), "sit_down")
    k.key(r.dur(0.6, 1.0), "sit_down", head_turn=r.sign() * r.u(10, 30), **arm((r.side(),), flex=r.u(40, 80)))
    k.key(r.dur(0.5, 0.8), "sit_down", head_turn=0, **hands)
    k.key(r.dur(0.6, 0.9), "sit_down", root_pitch=40, spine_flex=12,
          **leg("lr", flex=40 + 55, knee=70, ankle=flat_feet_ankle(70, 95, 40)))
    k.home(r.dur(0.7, 1.0), "sit_down")


def walk_circle(k: KeyTrack, r: Rand) -> None:
    """One circle through the origin, centre (direction * radius, 0); yaw follows the tangent."""
    radius, direction = r.u(0.35, 0.5), r.sign()
    period = r.dur(4.0, 5.5)
    steps = max(6, round(2 * math.pi * radius / 0.38))
    amp_hip, amp_knee, amp_arm = r.u(18, 25), r.u(35, 50), r.u(15, 25)
    n = max(24, int(period / 0.1))
    for i in range(1, n + 1):
        u = i / n
        s = u - 0.7 * math.sin(2 * math.pi * u) / (2 * math.pi)  # eases in and out, monotone
        theta = 2 * math.pi * s
        psi = math.pi * steps * s                                   # gait phase: pi per step
        env = min(1.0, s * steps / 1.5, (1 - s) * steps / 1.5)      # amplitude ramps over 1.5 steps
        hip, knee = amp_hip * env * math.sin(psi), amp_knee * env
        k.key(period / n, "walk_circle", anchor_l=0.0, anchor_r=0.0,
              root_tx=direction * radius * (1 - math.cos(theta)), root_ty=-radius * math.sin(theta),
              root_yaw=math.degrees(direction * theta),
              **leg("l", flex=5 + hip, knee=5 + knee * max(0.0, math.cos(psi))),
              **leg("r", flex=5 - hip, knee=5 + knee * max(0.0, -math.cos(psi))),
              **arm("l", flex=-amp_arm * env * math.sin(psi)), **arm("r", flex=amp_arm * env * math.sin(psi)))
    k.settle_yaw()
    k.home(r.dur(0.3, 0.5), "walk_circle")


def _turn(k: KeyTrack, r: Rand, degrees: float, label: str) -> None:
    """Turn on the spot by ``degrees`` (yaw relative to the base), stepping with alternate legs."""
    start = k.current("root_yaw")
    seconds = r.dur(1.4, 2.2) * abs(degrees) / 180.0
    steps = max(2, round(seconds * 2.2))
    n = steps * 2
    for i in range(1, n + 1):
        u = i / n
        s = 0.5 - 0.5 * math.cos(math.pi * u)
        side = "l" if (i // 2) % 2 == 0 else "r"
        lifted = i % 2 == 1 and i < n
        k.key(seconds / n, label, anchor_l=0.5, anchor_r=0.5, root_yaw=start + degrees * s,
              **leg((side,), flex=18 if lifted else 0, knee=30 if lifted else 3),
              **leg((_other(side),), flex=0, knee=3))


def rotate_in_place(k: KeyTrack, r: Rand) -> None:
    if r.rng.random() < 0.5:
        _turn(k, r, r.sign() * 360.0, "rotate_in_place")
    else:
        d = r.sign()
        _turn(k, r, d * 180.0, "rotate_in_place")
        k.hold(r.dur(0.2, 0.6), "rotate_in_place")
        _turn(k, r, -d * 180.0, "rotate_in_place")
    k.settle_yaw()
    k.home(r.dur(0.3, 0.5), "rotate_in_place")


def face_away(k: KeyTrack, r: Rand) -> None:
    d = r.sign()
    _turn(k, r, d * 180.0, "face_away")
    k.key(0.3, "face_away", **leg("lr", flex=0, knee=3))
    # a slow D1 movement with the neutral stance turned away from the camera
    base, first = k.base_yaw, len(k.labels)
    k.base_yaw = base + math.radians(d * 180.0)
    (raise_arms_side if r.rng.random() < 0.5 else raise_arms_front)(k, r)
    k.base_yaw = base
    k.labels[first:] = ["face_away"] * (len(k.labels) - first)
    _turn(k, r, d * 180.0 if r.rng.random() < 0.5 else -d * 180.0, "face_away")
    k.settle_yaw()
    k.home(r.dur(0.3, 0.5), "face_away")


# ------------------------------------------------------------------------------------ sequences
Primitive = Callable[[KeyTrack, Rand], None]

CLASS_PRIMITIVES: dict[str, dict[str, Primitive]] = {
    "D1": {"stand_idle": stand_idle, "raise_arms_front": raise_arms_front, "raise_arms_side": raise_arms_side,
           "bend_forward": bend_forward, "bend_side": bend_side},
    "D2": {"wave": wave, "arm_circles": arm_circles, "leg_raise_front": leg_raise_front,
           "leg_raise_side": leg_raise_side, "knee_lift": knee_lift, "squat": squat},
    "D3": {"kick_front": kick_front, "jumping_jack": jumping_jack, "punching": punching, "jump": jump},
    "D4": {"sit_down": sit_down, "walk_circle": walk_circle, "rotate_in_place": rotate_in_place,
           "face_away": face_away},
}
_PAUSE = {"D1": (0.4, 1.0), "D2": (0.3, 0.7), "D3": (0.2, 0.5), "D4": (0.3, 0.7)}


def neutral_channels(r: Rand) -> np.ndarray:
    """The relaxed standing pose of a take (C,) in radians: arms at the sides, knees nearly straight."""
    v = np.zeros(len(CHANNELS))
    deg = {"shoulder_l_abduct": -r.u(24, 32), "shoulder_r_abduct": -r.u(24, 32), "elbow_l_flex": r.u(0, 10),
           "elbow_r_flex": r.u(0, 10), "hip_l_abduct": -r.u(1, 4), "hip_r_abduct": -r.u(1, 4),
           "knee_l_flex": 3.0, "knee_r_flex": 3.0}
    for name, d in deg.items():
        v[sk.dof_index(name)] = math.radians(d)
    v[CHANNELS.index("anchor_l")] = v[CHANNELS.index("anchor_r")] = 0.5
    return v


def build_keytrack(difficulty: str, seconds: float, rng: np.random.Generator, only=None) -> KeyTrack:
    """Keyframes of at least ``seconds`` of class ``difficulty``: primitives (all of the class's,
    or those named in ``only``) in a seeded order."""
    r = Rand(rng, speed=float(rng.uniform(0.85, 1.15)))
    k = KeyTrack(neutral_channels(r))
    prims = {n: f for n, f in CLASS_PRIMITIVES[difficulty].items() if only is None or n in only}
    seat = {"thigh": r.u(80, 92), "pitch": r.u(5, 15), "ankle": r.u(0, 10)}  # one box per take
    k.hold(r.u(0.3, 0.8), "neutral")
    order: list[str] = []
    last = None
    while k.now < seconds + 0.1:
        if not order:
            order = list(rng.permutation(sorted(prims)))
            if order[0] == last and len(order) > 1:
                order.append(order.pop(0))
        name = order.pop(0)
        if name == "sit_down":
            sit_down(k, r, seat)
        else:
            prims[name](k, r)
        last = name
        k.hold(r.u(*_PAUSE[difficulty]), "neutral")
    return k
