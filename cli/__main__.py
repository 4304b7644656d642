"""`python -m cli ...` is `fedcdl ...` (the launcher starts its children this way)."""

from cli.app import main

main()
