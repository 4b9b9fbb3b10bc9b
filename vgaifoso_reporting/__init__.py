"""Reporting: results tables, learning-curve figures and the one overview table, drawn from run folders
and report archives alone (`vgaifoso report`). Reads vgaifoso_experiments and vgaifoso_core; nothing
below imports it."""
