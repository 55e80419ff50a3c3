"""The station's commands: one module per command group, its parser beside its run functions."""
