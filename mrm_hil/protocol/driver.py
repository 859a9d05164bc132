"""The protocol object a plug-in registers: its name, its two sides, its bus schedule and its
description file."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path

from mrm_hil.errors import ProtocolError
from mrm_hil.protocol.schedule import FrameSpec


class ProtocolDriver(ABC):
    """What a protocol plug-in registers in the entry-point group "mrm_hil.protocols"."""

    name: str
    version: int = 1
    #: modules of the plug-in holding numba kernels with cache=True (the CLI compiles them before a
    #: loop starts, and their sources say when the cache must be made again)
    kernel_modules: tuple[str, ...] = ()

    @abstractmethod
    def host_link(self, profile):
        """A new mrm_hil.protocol.host.HostLink for one session of `profile`."""

    @abstractmethod
    def module_link(self, profile):
        """A new mrm_hil.protocol.module.ModuleLink: the emulated modules' side, for `profile`."""

    @abstractmethod
    def cycle_frames(self, n_joints: int, force_sensor: bool, node_ids=None) -> list[FrameSpec]:
        """The bus schedule: every frame of a control cycle and of the protocol's own clocks.
        ProtocolError for node ids the protocol cannot carry."""

    def check_profile(self, profile) -> None:
        """What the protocol needs of a profile beyond the common checks ([bus.options], its
        joints' fields): ProtocolError naming what is wrong. This default takes no options."""
        if profile.bus.options:
            raise ProtocolError(f"takes no bus.options, got {', '.join(sorted(profile.bus.options))}")

    def profile_frames(self, profile) -> list[FrameSpec]:
        """The bus schedule of a profile's bus (cycle_frames of its joints and sensor; a protocol
        whose schedule depends on its options overrides this)."""
        return self.cycle_frames(profile.n_joints, profile.force_sensor.present, [j.node_id for j in profile.joints])

    def max_motor_torque_nm(self) -> float | None:
        """The largest motor-side torque a command of the protocol carries, N·m (a profile's
        torque_limit_nm above it is refused); None: none of the protocol's own (the drive's
        description, its rated torque, bounds it)."""
        return None

    def description_file(self) -> Path | None:
        """The protocol's description for third-party tools (a DBC, an EDS), if it has one."""
        return None

    def __repr__(self) -> str:
        return f"<protocol {self.name} v{self.version}>"
