"""Starting a run: the launcher, the fork server, the in-memory engine, compose and chaos."""
