"""The algorithm registry: what each imitation algorithm needs and builds, in one place.

Every question the rest of the code asks of an algorithm (does it render frames, has it a state
observer, may it read the expert's true states and why, how many learners does it take on Ray, which
reward model does it train) is answered by its `Algorithm` entry, never by comparing names. Adding a
baseline is one entry here, with a factory building its `imitation.RewardModel`.

Kept light (no torch at import) so that config validation and sweep planning can read it: each
factory imports its reward model when it is called.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .demos import StatesPurpose

if TYPE_CHECKING:
    from .imitation import RewardContext, RewardModel


@dataclass(frozen=True)
class Algorithm:
    """One imitation algorithm's needs and its reward model's factory."""

    name: str
    # The imitator's rollouts render frames (the replay holds (state, frames) pairs).
    needs_frames: bool
    # A state observer learns frames -> states on the imitator's pairs (its own learner on Ray).
    has_observer: bool
    # The discriminator reads state transitions, true or observed (DAC's absorbing state's home).
    state_discriminator: bool
    # The expert's true states it reads, and why (None: never): GAIfO's D trains on them; the
    # observer's analysis only measures its error on them.
    expert_states: StatesPurpose | None
    # It cannot run without the expert's states file (the privileged baseline).
    expert_states_required: bool
    # A control: its reward never looks at the demonstrations (survival-bias check).
    control: bool
    # (RewardContext) -> RewardModel.
    build: Callable[[RewardContext], RewardModel]

    @property
    def trains_on_observed_states(self) -> bool:
        """Its discriminator learns on the observer's predicted states (the method itself; not the
        control, whose D stays untrained): the observer options (joint loss, confidence, novelty) are its."""
        return self.has_observer and not self.control

    @property
    def learners(self) -> int:
        """Learner actors on Ray: policy and reward, and the observer's where it has one."""
        return 3 if self.has_observer else 2

    def reads_expert_states(self, states_file_exists: bool) -> StatesPurpose | None:
        """The purpose to load the expert's states with, or None to leave them unread: required ones
        always, the analysis's only where the file is there."""
        if self.expert_states is None or not (self.expert_states_required or states_file_exists):
            return None
        return self.expert_states


def _constant(ctx: RewardContext) -> RewardModel:
    from .imitation import ConstantReward
    return ConstantReward()


def _gaifo(ctx: RewardContext) -> RewardModel:
    from .imitation import GAIfOReward
    if ctx.expert_states is None:
        raise ValueError("gaifo needs the expert's true states file beside the demos (it is the privileged baseline)")
    return GAIfOReward(ctx.cfg, ctx.expert_states, ctx.demo.episode_lengths, ctx.device, ctx.time_limit)


def _observed_states(train_discriminator: bool) -> Callable[[RewardContext], RewardModel]:
    def build(ctx: RewardContext) -> RewardModel:
        from .imitation import VGAIfOSOReward
        return VGAIfOSOReward(ctx.cfg, ctx.state_dim, ctx.demo, ctx.observer_role(), ctx.device,
                              train_discriminator=train_discriminator, time_limit=ctx.time_limit)
    return build


def _vgaifo(ctx: RewardContext) -> RewardModel:
    from .imitation import VGAIfOReward
    return VGAIfOReward(ctx.cfg, ctx.demo, ctx.frames(), ctx.device)


def _tcn(ctx: RewardContext) -> RewardModel:
    from .imitation import TCNReward
    return TCNReward(ctx.cfg, ctx.demo, ctx.frames(), ctx.device, ctx.rng)


_ANALYSIS = StatesPurpose.OBSERVER_ANALYSIS
REGISTRY: dict[str, Algorithm] = {a.name: a for a in (
    Algorithm("vgaifo-so", needs_frames=True, has_observer=True, state_discriminator=True, expert_states=_ANALYSIS,
              expert_states_required=False, control=False, build=_observed_states(train_discriminator=True)),
    Algorithm("gaifo", needs_frames=False, has_observer=False, state_discriminator=True,
              expert_states=StatesPurpose.GAIFO_PRIVILEGED, expert_states_required=True, control=False, build=_gaifo),
    Algorithm("vgaifo", needs_frames=True, has_observer=False, state_discriminator=False, expert_states=None,
              expert_states_required=False, control=False, build=_vgaifo),
    Algorithm("tcn", needs_frames=True, has_observer=False, state_discriminator=False, expert_states=None,
              expert_states_required=False, control=False, build=_tcn),
    # +1 per step whatever happens.
    Algorithm("control-constant", needs_frames=False, has_observer=False, state_discriminator=False, expert_states=None,
              expert_states_required=False, control=True, build=_constant),
    # VGAIfO-SO's whole pipeline with D left at its initial weights.
    Algorithm("control-untrained-d", needs_frames=True, has_observer=True, state_discriminator=True,
              expert_states=_ANALYSIS, expert_states_required=False, control=True,
              build=_observed_states(train_discriminator=False)),
)}

ALGORITHMS: tuple[str, ...] = tuple(REGISTRY)
"""The algorithms' names, in the order tables and plots list them."""

CONTROLS: tuple[str, ...] = tuple(a.name for a in REGISTRY.values() if a.control)
"""The controls, whose rewards never look at the demonstrations."""


def algorithm(name: str) -> Algorithm:
    """The registry's entry; KeyError names the choices."""
    try:
        return REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown algorithm {name!r}; choose from {', '.join(ALGORITHMS)}") from None


def describe(names: Any = None) -> str:
    """'a, b, c': the names of the algorithms whose entry passes `names` (a predicate), or all."""
    return ", ".join(a.name for a in REGISTRY.values() if names is None or names(a))
