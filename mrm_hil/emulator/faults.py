"""Injected faults as data, applied by one layer between the emulated modules and the bus.

The modules' rules run as always (emulator/cycle.py, compiled); the layer only says, at a session
time, which modules hear nothing and answer nothing (silence, never-appear), which of them miss a
command (drop-command), what their encoders read (encoder-jump adds to the link angle,
stuck-encoder freezes the link count at its value when the fault began: rows of the modules'
arrays the compiled cycle reads), which modules fail (module-fault), whose state reports are
lost (drop-status: mrmcan's STATUS, a CANopen drive's heartbeat and EMCY), and what happens to
their answers on the way out (drop, corrupt, delay, reorder, duplicate, a babbling node's flood that
leaves no answer through). A counted fault takes that many frames, in the order the modules answer.
The grammar of a fault: mrm_hil/fault_specs.py.
"""

from __future__ import annotations

from mrm_hil.fault_specs import FaultKind, FaultSpec

BABBLE_ID = 0x001  # wins arbitration against every frame of the protocols shipped
BUS_FRAMES_PER_S_AT_1MBIT = 7400  # worst-case 8-byte frames (135 bits) at 1 Mbit/s
_NO_STUCK, _STUCK_HOLD, _STUCK_CAPTURE = 0, 1, 2  # ModuleArrays.link_stuck


class FaultLayer:
    def __init__(self, faults: tuple[FaultSpec, ...] = ()):
        self.faults = tuple(faults)
        self.reset()

    def reset(self) -> None:
        """Forget what the faults did so far (counts used, frozen encoders, held frames)."""
        self._used: dict[int, int] = {}  # per fault index: frames affected so far
        self._stuck_counts: dict[int, int] = {}  # per stuck-encoder fault: the frozen link count
        self._capturing: dict[int, int] = {}  # joint -> the stuck fault whose count this answer captures
        self.held: dict[int, list] = {}  # per joint: frames a delay or reorder holds back

    def active(self, kind: FaultKind, joint: int | None, t_s: float):
        for idx, f in enumerate(self.faults):
            if f.kind is kind and (joint is None or f.joint - 1 == joint) and f.active(t_s):
                yield idx, f

    def take(self, kind: FaultKind, joint: int, t_s: float) -> bool:
        """True if a counted fault of this kind takes this frame."""
        for idx, f in self.active(kind, joint, t_s):
            used = self._used.get(idx, 0)
            if used < f.count:
                self._used[idx] = used + 1
                return True
        return False

    def silent(self, joint: int, t_s: float) -> bool:
        return any(True for _ in self.active(FaultKind.never_appear, joint, t_s)) or any(
            True for _ in self.active(FaultKind.silence, joint, t_s))

    def reports_lost(self, joint: int, t_s: float) -> bool:
        """The module's periodic state reports do not go out (silent, or drop-status)."""
        return self.silent(joint, t_s) or any(True for _ in self.active(FaultKind.drop_status, joint, t_s))

    def babbling(self, t_s: float) -> bool:
        """A node floods the bus: no other frame gets through."""
        return any(f.rate_hz >= BUS_FRAMES_PER_S_AT_1MBIT for _, f in self.active(FaultKind.babble, None, t_s))

    def module_fault(self, joint: int, t_s: float) -> int | None:
        """The code of an active module fault of the joint (the first), or None."""
        return next((f.code for _, f in self.active(FaultKind.module_fault, joint, t_s)), None)

    # ------------------------------------------------------------- a command
    def deaf(self, addressed, t_s: float) -> None:
        """The modules that do not take this command (silent, or it is dropped for them)."""
        for i in range(len(addressed)):
            if addressed[i] and (self.silent(i, t_s) or self.take(FaultKind.drop_command, i, t_s)):
                addressed[i] = 0

    def set_encoders(self, arrays, addressed, t_s: float) -> None:
        """The link encoders' faults of the modules about to answer, as the compiled cycle reads
        them: the sum of the active jumps, and a stuck count (captured by this answer if the fault
        has none yet)."""
        self._capturing = {}
        for i in range(len(addressed)):
            if not addressed[i]:
                continue
            arrays.link_jump_rad[i] = sum(f.size_rad for _, f in self.active(FaultKind.encoder_jump, i, t_s))
            stuck = next(iter(self.active(FaultKind.stuck_encoder, i, t_s)), None)
            if stuck is None:
                arrays.link_stuck[i] = _NO_STUCK
            elif stuck[0] in self._stuck_counts:
                arrays.link_stuck[i] = _STUCK_HOLD
                arrays.link_stuck_count[i] = self._stuck_counts[stuck[0]]
            else:
                arrays.link_stuck[i] = _STUCK_CAPTURE
                self._capturing[i] = stuck[0]

    def answers(self, arrays, joints: list[int], frames: list, t_s: float, babbling: bool) -> list:
        """The modules' answers (the frames of joints[k], in order: one each, or as many each as a
        protocol answers with, e.g. a CANopen drive's two TPDOs) as they leave: held ones of
        earlier cycles first, then each joint's dropped, corrupted (its first frame: the
        measurement), held back or duplicated as the faults say."""
        for i, idx in self._capturing.items():  # the stuck counts this answer captured
            self._stuck_counts[idx] = int(arrays.link_stuck_count[i])
        per_joint = len(frames) // len(joints) if joints else 1
        out = []
        for k, i in enumerate(joints):
            group = frames[k * per_joint:(k + 1) * per_joint]
            held = self.held.pop(i, None)
            if held:  # a delayed or reordered answer from an earlier cycle goes out now
                out.extend(held)
            if babbling or self.take(FaultKind.drop_feedback, i, t_s):
                continue
            if self.take(FaultKind.corrupt, i, t_s):
                first = group[0]
                group = [(first[0], bytes([first[1][0] ^ 0x01]) + first[1][1:])] + group[1:]
            if self.take(FaultKind.delay, i, t_s) or self.take(FaultKind.reorder, i, t_s):
                self.held.setdefault(i, []).extend(group)
                continue
            out.extend(group)
            if self.take(FaultKind.duplicate, i, t_s):
                out.extend(group)
        return out

    def babble(self, period_ns: int, t_s: float) -> list:
        """The frames a babbling node floods the bus with in one period (40 at most a call)."""
        out = []
        for _, f in self.active(FaultKind.babble, None, t_s):
            per_cycle = max(1, int(f.rate_hz * period_ns * 1e-9))
            out.extend((BABBLE_ID, bytes([0xFF] * 8)) for _ in range(min(per_cycle, 40)))
        return out
