"""What a joint-module protocol is, in the terms of the host and the emulator (docs/ARCHITECTURE.md,
"How to add a protocol"): a protocol object (driver.py) gives a session its HostLink (host.py) and
the emulator its ModuleLink (module.py), in SI units and the project's drive states (types.py),
never ids or bits; registry.py finds one by the profile's `bus.protocol`."""
