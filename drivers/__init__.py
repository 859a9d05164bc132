"""Joint-module protocol drivers, found through the entry-point group "mrm_hil.protocols"."""
