"""The `fedcdl` command line: imports everything, imported by nothing."""
