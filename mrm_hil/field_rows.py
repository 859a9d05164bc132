"""State kept as one numpy row per field, one column per joint or module: the store that a
compiled cycle and the Python paths share (emulator/modules.py, host/joint_state.py)."""

from __future__ import annotations

import numpy as np


class FieldRows:
    """ints[row, j] and floats[row, j] for the fields named in order; each field also an
    attribute (a view of its row)."""

    def __init__(self, n: int, int_fields, float_fields):
        self.n = n
        self.ints = np.zeros((len(int_fields), n), np.int64)
        self.floats = np.zeros((len(float_fields), n), np.float64)
        for k, name in enumerate(int_fields):
            setattr(self, name, self.ints[k])
        for k, name in enumerate(float_fields):
            setattr(self, name, self.floats[k])
