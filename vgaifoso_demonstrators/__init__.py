"""Demonstrators: the shipped experts (PPO, SAC on the true reward), and demonstrations imported from
Minari datasets or video files. Reads vgaifoso_core; the algorithm never imports it."""
