"""The `piezo-ilc` command line: one module per sub-command family."""
