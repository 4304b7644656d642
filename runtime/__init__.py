"""What every process of a run shares: settings, the run directory, records, checkpoints, reports."""
