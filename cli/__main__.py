"""`python -m fedcdl.cli ...` is `fedcdl ...` (the launcher starts its children this way)."""

from fedcdl.cli.app import main

main()
