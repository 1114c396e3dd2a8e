"""The BRL TacTip: the simulated sensor library and both sensor systems (simulated, camera)."""
