"""The servo loop: its config, the loop's systems, the builder, the run and its summary."""
