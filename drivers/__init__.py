"""Joint-module protocol drivers, each an implementation of mrm_hil/protocol/, registered in the
entry-point group "mrm_hil.protocols" (mrm_hil/protocol/registry.py finds them)."""
