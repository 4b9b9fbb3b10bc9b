"""Experiments: sweep planning (specs, run names, run status), run locks, report archives of runs and the
statistics over seeds. Reads vgaifoso_core; reporting and the command line read it."""
