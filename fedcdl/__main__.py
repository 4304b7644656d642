"""``python -m fedcdl ...`` is ``fedcdl ...``."""

from fedcdl.cli.app import main

main()
