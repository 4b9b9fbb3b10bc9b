"""The networks: policy and value MLPs, the frame CNN shared by the observer, VGAIfO's discriminator
and TCN, and the state-transition discriminator.

Frames enter the CNNs as uint8 [B, H, W, C] (C = 3 * frames) and are viewed as NCHW with channels-last
memory, which made the CNN about 4x faster to train on our CPUs (docs/background.md).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch
from torch import nn


def orthogonal_init(layer: nn.Module, gain: float = math.sqrt(2), bias: float = 0.0) -> nn.Module:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int, activation: type[nn.Module], out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    last = in_dim
    for width in hidden:
        layers += [orthogonal_init(nn.Linear(last, width)), activation()]
        last = width
    layers.append(orthogonal_init(nn.Linear(last, out_dim), gain=out_gain))
    return nn.Sequential(*layers)


class ActorCritic(nn.Module):
    """Gaussian policy with a state-independent log-std, and a separate value MLP (CleanRL's shape)."""

    def __init__(self, state_dim: int, action_dim: int, hidden: tuple[int, ...] = (64, 64), init_log_std: float = 0.0):
        super().__init__()
        self.actor_mean = mlp(state_dim, hidden, action_dim, nn.Tanh, out_gain=0.01)
        self.critic = mlp(state_dim, hidden, 1, nn.Tanh, out_gain=1.0)
        self.actor_log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std)))

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def distribution(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mean = self.actor_mean(obs)
        # No argument validation: a diverged update must show as a non-finite loss (which the learner
        # undoes, vgaifoso_core.divergence), not as a ValueError from inside the distribution.
        return torch.distributions.Normal(mean, self.actor_log_std.expand_as(mean).exp(), validate_args=False)

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(log-prob of actions, entropy, value), each [B]."""
        dist = self.distribution(obs)
        return dist.log_prob(actions).sum(-1), dist.entropy().sum(-1), self.value(obs)


def numpy_to_tensor(array: np.ndarray, device: torch.device | None = None, dtype: torch.dtype | None = None) -> torch.Tensor:
    """`torch.as_tensor` that never aliases read-only memory. Ray hands arrays over read-only, straight from
    its object store; a tensor sharing them could be written in place, which torch warns is undefined.
    Those arrays are copied once, converted on the way (a batch is small next to the network's work);
    writable ones are shared."""
    if not array.flags.writeable:
        return torch.tensor(array, dtype=dtype, device=device)
    return torch.as_tensor(array, dtype=dtype, device=device)


def frames_to_tensor(frames: np.ndarray, device: torch.device) -> torch.Tensor:
    """uint8 [B, H, W, C] -> float [B, C, H, W] in [0, 1], channels-last in memory.

    The conversion runs on the contiguous NHWC layout, and the NCHW tensor is only a permuted view of
    it: an NHWC buffer already is channels-last NCHW, so no second pass over the batch is needed (the
    permute-then-convert order converted through strided memory, at a third of the speed).
    Read-only frames (Ray's object store) are not copied: the uint8 view is only read, into a new float
    tensor. With a copy of each batch (10 MB for 256 stacks), the observer learner's memory grew by a third
    over the 60 s soak test."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        x = torch.from_numpy(np.ascontiguousarray(frames))
    x = x.to(device, non_blocking=True).to(torch.float32).div_(255.0)
    return x.permute(0, 3, 1, 2)


class FrameInputBuffer:
    """`frames_to_tensor` into one float buffer reused from call to call: the same values, without a
    fresh 19 MB allocation per minibatch (128 stacks of 9 channels at 64x64), which fragmented the
    learners' heaps (the observer learner grew by one such block every few iterations) or, mapped
    afresh each time, cost a third of inference's rate. The tensor returned is a view of the buffer,
    valid until the next call: one forward (and its backward) per call."""

    def __init__(self, device: torch.device):
        self.device = device
        self._buffer: torch.Tensor | None = None

    def __call__(self, frames: np.ndarray) -> torch.Tensor:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
            x = torch.from_numpy(np.ascontiguousarray(frames))
        if self._buffer is None or self._buffer.shape[0] < x.shape[0] or self._buffer.shape[1:] != x.shape[1:]:
            self._buffer = torch.empty(x.shape, dtype=torch.float32, device=self.device)
        out = self._buffer[: x.shape[0]]
        out.copy_(x.to(self.device, non_blocking=True)).div_(255.0)
        return out.permute(0, 3, 1, 2)


INFERENCE_CHUNK = 128
"""Frames per forward pass when predicting without gradients. On a CPU a chunk of 128 frame stacks keeps
each buffer (19 MB of floats for 9 channels at 64x64) under glibc's largest heap allocation, so it is
reused rather than mapped afresh: 1024 ran at 0.65 of 128's rate in one process here. On a GPU a larger
chunk would be faster; the learners' batches are small either way."""


@torch.no_grad()
def forward_in_chunks(forward, inputs: np.ndarray, chunk: int, empty_shape: tuple[int, ...] = (0,)) -> np.ndarray:
    """`forward` (a numpy slice -> tensor) over `inputs` in chunks, without gradients: large batches
    of frames never sit in memory as float tensors all at once."""
    outs = [forward(inputs[i : i + chunk]).cpu().numpy() for i in range(0, len(inputs), chunk)]
    return np.concatenate(outs) if outs else np.zeros(empty_shape)


class ConvEncoder(nn.Module):
    """Three convolutions (Nature-DQN widths) and a dense layer: frames -> feature vector."""

    def __init__(self, in_channels: int, height: int, width: int, features: int = 256):
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(in_channels, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = self.convs(torch.zeros(1, in_channels, height, width)).shape[1]
        self.dense = nn.Sequential(nn.Linear(flat, features), nn.ReLU())
        self.out_features = features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.dense(self.convs(x))


class CNNRegressor(nn.Module):
    """Frames -> a vector: the state observer (out = state_dim), VGAIfO's D (out = 1), TCN (out = embedding)."""

    def __init__(self, in_channels: int, height: int, width: int, out_dim: int):
        super().__init__()
        self.encoder = ConvEncoder(in_channels, height, width)
        self.head = nn.Linear(self.encoder.out_features, out_dim)
        self.to(memory_format=torch.channels_last)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.encoder(x))


class TransitionDiscriminator(nn.Module):
    """MLP over (s, s') concatenated; outputs logits_imitator_is_high [B]."""

    def __init__(self, state_dim: int, hidden: tuple[int, ...] = (100, 100)):
        super().__init__()
        self.net = mlp(2 * state_dim, hidden, 1, nn.ReLU, out_gain=1.0)

    def forward(self, transitions: torch.Tensor) -> torch.Tensor:
        return self.net(transitions).squeeze(-1)
