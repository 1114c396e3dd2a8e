"""The station: its config, MakeStation and the arm drivers."""
