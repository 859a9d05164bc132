"""mrmcan's host link builds the cycle's TORQUE_CMD frames compiled (drivers/mrmcan/host_compiled.py):
byte for byte the frames of the codec's own encoder (round half to even on the 0.0005 N·m step,
clamped to +-1.0235 N·m), for node ids in one group and in two; a torque that is not finite is
refused by the codec, naming it."""

from __future__ import annotations

import math
import random

import pytest

from mrm_hil.config import load_profile
from mrm_hil.drivers.mrmcan import codec
from mrm_hil.drivers.mrmcan.host import MrmcanHostLink
from mrm_hil.errors import ProtocolError


def _codec_frames(profile, torques, enables, counter):
    by_group = {}
    for i, j in enumerate(profile.joints):
        group, slot = codec.command_slot(j.node_id)
        t, e = by_group.setdefault(group, ([0.0] * 4, [False] * 4))
        t[slot], e[slot] = torques[i], enables[i]
    frames = [codec.encode_torque_command(t, e, counter, g)[0] for g, (t, e) in sorted(by_group.items())]
    return [(f.arbitration_id, f.data) for f in frames]


@pytest.mark.parametrize("node_ids", [(1, 2, 3), (2, 5, 9)])
def test_the_compiled_command_frames_are_the_codecs(node_ids):
    base = load_profile("mrm3")
    joints = [dict(j.model_dump(mode="json"), node_id=node) for j, node in zip(base.joints, node_ids)]
    profile = base.with_overrides(joints=joints)
    link = MrmcanHostLink(profile)
    rng = random.Random(3)
    step = codec.TORQUE_STEP_NM
    for _ in range(5000):
        torques = [rng.choice([rng.uniform(-1.5, 1.5), (rng.randint(-2100, 2100) + 0.5) * step, 0.0, -0.0,
                               codec.TORQUE_LIMIT_NM, -codec.TORQUE_LIMIT_NM - step]) for _ in node_ids]
        enables = [rng.random() < 0.5 for _ in node_ids]
        counter = (link.command_counter + 1) % 16
        assert link.command_frames(torques, enables) == _codec_frames(profile, torques, enables, counter)


def test_a_torque_that_is_not_finite_is_refused_naming_it(mrm2):
    link = MrmcanHostLink(mrm2)
    with pytest.raises(ProtocolError, match="torque_1"):
        link.command_frames([0.1, math.nan], [True, True])
