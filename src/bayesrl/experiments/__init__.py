"""Experiments: the runner, results store and command line (grown by the platform issue)."""
