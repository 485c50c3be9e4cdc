"""A run on the host: the loop, its grid, its files and record, checkpoints, signals, evaluation, video."""
