"""ABB's interfaces: the RAPID socket and EGM protocols and their emulators (no diagram, no scenario)."""
