"""The paper's reference numbers, for the report to put beside ours.

Source: the authors' poster of Karnan et al. 2022 (the table in docs/background.md), read off its
plots (the bar plot of Fig. 3 at 10 demonstration trajectories and the learning curves of Fig. 4 at
2M env steps). The poster's envs were `-v2`; ours are `-v5`, so the
numbers are a guide to the shape of the result, not a target to match digit by digit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

PAPER_NUM_DEMOS = 10
"""Demonstration trajectories behind every number here."""

PAPER_ENV_STEPS = 2_000_000
"""Env steps of imitator interaction behind every number here."""


@dataclass(frozen=True)
class PaperNumber:
    """One number read off the poster."""

    # The value: a normalized return (0 random, 1 demonstrator) or a raw average return.
    value: float
    # Which of the two `value` is.
    kind: Literal["normalized", "average_return"]
    # Whether the source states it only roughly ("about", "near the expert").
    approximate: bool = False

    def label(self) -> str:
        """As the report's table prints it, e.g. '0.99', '~0.2', 'return ~4050'."""
        text = f"{self.value:.2f}" if self.kind == "normalized" else f"return {self.value:.0f}"
        if self.approximate:
            text = ("return ~" + text[len("return "):]) if self.kind == "average_return" else "~" + text
        return text


def _n(value: float, approximate: bool = False) -> PaperNumber:
    return PaperNumber(value, "normalized", approximate)


def _ret(value: float) -> PaperNumber:
    return PaperNumber(value, "average_return", approximate=True)


# The poster at 10 demonstrations (table in docs/background.md): normalized returns, and average
# returns on HalfCheetah at 2M steps; InvertedPendulum: all near the expert. Keyed by the env's name without its version suffix, then by algorithm.
PAPER_RESULTS: dict[str, dict[str, PaperNumber]] = {
    "InvertedPendulum": {"vgaifo-so": _n(1.0, True), "gaifo": _n(1.0, True), "vgaifo": _n(1.0, True)},
    "InvertedDoublePendulum": {"vgaifo-so": _n(0.99), "gaifo": _n(0.96), "vgaifo": _n(0.27), "tcn": _n(0.0, True)},
    "Hopper": {"vgaifo-so": _n(0.96), "gaifo": _n(1.01), "vgaifo": _n(0.81), "tcn": _n(0.0, True)},
    "Walker2d": {"vgaifo-so": _n(0.54), "gaifo": _n(0.98), "vgaifo": _n(0.13), "tcn": _n(0.0, True)},
    "Swimmer": {"vgaifo-so": _n(0.71), "gaifo": _n(0.97), "vgaifo": _n(0.33), "tcn": _n(0.2, True)},
    "HalfCheetah": {"vgaifo-so": _ret(2400), "gaifo": _ret(4050), "vgaifo": _ret(-850), "tcn": _n(0.0, True)},
}

# The expert returns on the poster (-v2 envs).
PAPER_EXPERT_RETURNS: dict[str, float] = {
    "InvertedDoublePendulum": 8908.0, "Hopper": 3565.0, "Walker2d": 5585.0, "Swimmer": 126.0,
}


def env_family(env_id: str) -> str:
    """'Hopper-v5' -> 'Hopper': the poster's numbers are per env, whatever the version."""
    name, sep, version = env_id.rpartition("-v")
    return name if sep and version.isdigit() else env_id


def paper_number(env_id: str, algo: str, num_demos: int) -> PaperNumber | None:
    """The poster's number for this env and algorithm, only at its demo count (10); else None."""
    if num_demos != PAPER_NUM_DEMOS:
        return None
    return PAPER_RESULTS.get(env_family(env_id), {}).get(algo)
