"""A CANopen device's bring-up by its host, step by step without blocking: NMT commands and
expedited SDO transfers, each request sent with one cycle's frames and its answer read among a
later cycle's (a control loop cannot wait as python canopen's SdoClient does). A driver lists the
steps of its device (drivers/cia402/bringup.py: a CiA 402 drive; drivers/mit/host.py: a CiA 406
encoder); the caller decides how long to wait (its phase's budget) and ends the bring-up when it
stops.

    bringup = Bringup(node_id, steps)
    each cycle: send bringup.frames(); hand it every received frame (bringup.absorb); until
    bringup.done (values: what was read) or bringup.failure (one line).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from . import sdo

NMT_START, NMT_PRE_OPERATIONAL = 0x01, 0x80
_INVALID = 0x8000_0000
RESEND_AFTER_CALLS = 25  # cycles an SDO answer may take before the request goes again (25 ms at 1 kHz)


@dataclass(frozen=True)
class Step:
    """One step: an NMT command (nmt set), or an SDO download (value set) or upload of index:sub;
    an upload's `check` says what is wrong with the value read, given the values kept before it
    (None: nothing), `keep` names it."""

    what: str
    index: int = 0
    sub: int = 0
    value: int | None = None
    size: int = 4
    nmt: int | None = None
    check: object = None  # Callable[[int, dict[str, int]], str | None]: the value, those kept before it
    keep: str | None = None


def pdo_steps(comm: int, mapping: int, cob_id: int, transmission: int, objects: list[int], name: str) -> list[Step]:
    """Remap a PDO as CiA 301 says: invalidate it, clear its mapping, map, count, set its
    transmission type, validate it."""
    steps = [Step(f"{name}: invalidate", comm, 1, cob_id | _INVALID), Step(f"{name}: clear", mapping, 0, 0, size=1)]
    steps += [Step(f"{name}: map 0x{word:08X}", mapping, k + 1, word) for k, word in enumerate(objects)]
    return steps + [Step(f"{name}: {len(objects)} objects", mapping, 0, len(objects), size=1),
                    Step(f"{name}: transmission type {transmission}", comm, 2, transmission, size=1),
                    Step(f"{name}: valid", comm, 1, cob_id)]


@dataclass
class Bringup:
    node_id: int
    steps: list[Step]
    position: int = 0
    waiting: bool = False
    failure: str | None = None
    values: dict[str, int] = field(default_factory=dict)
    resent: int = 0  # SDO requests sent again for want of an answer
    _waited: int = 0

    @property
    def done(self) -> bool:
        return self.position >= len(self.steps) and self.failure is None

    @property
    def step(self) -> Step | None:
        return self.steps[self.position] if self.position < len(self.steps) else None

    def frames(self) -> list[tuple[int, bytes]]:
        """The frames to send now: NMT steps at once (a drive does not answer them), up to the
        next SDO request, which is then awaited; an SDO request unanswered for RESEND_AFTER_CALLS
        calls (cycles) is sent again (an expedited transfer is idempotent; a lost request or answer
        must not end the bring-up; the caller's phase budget still bounds it)."""
        out = []
        if self.waiting and self.failure is None:
            self._waited += 1
            if self._waited >= RESEND_AFTER_CALLS:
                self._waited = 0
                self.resent += 1
                out.append(self._request(self.step))
            return out
        while not self.waiting and self.failure is None and (step := self.step) is not None:
            if step.nmt is not None:
                out.append((0x000, bytes((step.nmt, self.node_id))))
                self.position += 1
                continue
            out.append(self._request(step))
            self.waiting, self._waited = True, 0
        return out

    def _request(self, step: Step) -> tuple[int, bytes]:
        if step.value is None:
            request = sdo.upload_request(step.index, step.sub)
        else:
            request = sdo.download_request(step.index, step.sub, (step.value & (1 << 8 * step.size) - 1)
                                           .to_bytes(step.size, "little"))
        return sdo.REQUEST_BASE + self.node_id, request

    def absorb(self, can_id: int, data: bytes) -> None:
        """A received frame: the awaited answer moves the bring-up on (or ends it, failed)."""
        step = self.step
        if can_id != sdo.RESPONSE_BASE + self.node_id or not self.waiting or step is None:
            return
        response = sdo.parse_response(bytes(data))
        if response is None or (response.index, response.sub) != (step.index, step.sub):
            return
        self.waiting = False
        where = f"node {self.node_id}: {step.what} (0x{step.index:04X}:{step.sub:02X})"
        if response.kind == "abort":
            self.failure = f"{where}: {sdo.abort_text(response.code)}"
        elif (response.kind == "upload") != (step.value is None):
            self.failure = f"{where}: the drive answered a {response.kind} to a {'download' if step.value is not None else 'upload'}"
        else:
            if response.kind == "upload":
                value = int.from_bytes(response.data, "little")
                problem = step.check(value, self.values) if step.check is not None else None
                if problem is not None:
                    self.failure = f"{where}: {problem}"
                    return
                if step.keep is not None:
                    self.values[step.keep] = value
            self.position += 1
