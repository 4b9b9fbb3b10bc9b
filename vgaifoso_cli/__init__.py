"""The core command line (`vgaifoso train --serial`, `demos`, `expert`, `eval`, `report`): argument
checks and each command's lifecycle over the other packages. services/cli.py extends it with the Ray
runtime and `sweep`."""
