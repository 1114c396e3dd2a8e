"""Hardware interfaces: the ABB RAPID socket protocol (client and emulator), drivers and cameras."""
