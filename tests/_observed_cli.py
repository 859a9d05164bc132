"""`mrm-hil ARGS` with an observer (tests/_waits.py observed_cli): python _observed_cli.py PROGRESS ARGS...

After every cycle the session hands to its log writer (Session._write_cycle), the 8 bytes of
PROGRESS (a shared mapping: they survive a SIGKILL of this process) hold, little-endian,
period_index * 16 + the index of the session's state in _waits._STATES. Nothing else changes:
the CLI's own main() runs, with its signal handling, its log writer process and its exit codes.
"""

import mmap
import os
import struct
import sys

from mrm_hil.host import session as runtime

STATES = ("init", "discovering", "homing", "enabling", "running", "holding", "stopping", "stopped", "faulted")
assert tuple(s.value for s in runtime.SessionState) == STATES, "tests/_waits.py _STATES is out of date"

fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
os.ftruncate(fd, 8)
progress = mmap.mmap(fd, 8)
progress[:8] = struct.pack("<q", -1)
index = {s: i for i, s in enumerate(runtime.SessionState)}
write_cycle = runtime.Session._write_cycle


def observed_write_cycle(self, k, *args, **kwargs):
    write_cycle(self, k, *args, **kwargs)
    progress[:8] = struct.pack("<q", k * 16 + index[self.state])


runtime.Session._write_cycle = observed_write_cycle

if __name__ == "__main__":
    from mrm_hil.cli import main

    sys.argv = ["mrm-hil", *sys.argv[2:]]
    main()
