"""The JNN of the thesis (SPEC.md, Chapter V/VI): image conv stack + scalars -> Q-values.

Layers (names used for freezing in transfer learning): ``conv1`` Conv(32, 4x4, stride 4, ReLU),
``conv2`` Conv(64, 3x3, stride 2, ReLU), flatten, concat with the scalar vector, ``dense1``..
``dense3`` Dense(256, ReLU), ``head`` linear. The plain head is Dense(n_actions); the dueling head
is keras-rl's: Dense(n_actions + 1) whose first output is V and the rest A, combined by
``avg`` (Q = V + A - mean A), ``max`` (Q = V + A - max A) or ``naive`` (Q = V + A).

Appendix B of the thesis lists 887,203 parameters for a 30x100 image, 9 scalars and 3 actions.
That count comes from a Keras data-format mix-up: conv1 ran channels-first on the (1, 30, 100)
input and gave (32, 7, 25), and conv2 then read that tensor channels-last, i.e. as a 32x7 image
with 25 channels, giving (15, 3, 64) = 2,880 features (conv2: 25*9*64 + 64 = 14,464 parameters).
``conv_layout="thesis_keras"`` reproduces exactly that (permute before conv2); the default
``"channels_first"`` is the network as described in the text (conv2 over the 7x25 map with 32
channels, 64x3x12 = 2,304 features, 743,779 parameters for the same shapes).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

DuelingType = Literal["avg", "max", "naive"]
ConvLayout = Literal["channels_first", "thesis_keras"]


@dataclass(frozen=True)
class NetworkConfig:
    """Shape of the JNN; defaults from SPEC.md (Chapter VI Model-1: dueling 'avg')."""

    dueling: bool = True
    """Dueling head (V + A streams from the last hidden layer) instead of a plain Q head."""
    dueling_type: DuelingType = "avg"
    """How V and A combine: 'avg' (thesis), 'max' or 'naive'."""
    conv_layout: ConvLayout = "channels_first"
    """'channels_first' (as the text says) or 'thesis_keras' (the Appendix B parameter count)."""
    conv1_filters: int = 32
    """Filters of the first convolution (4x4, stride 4)."""
    conv2_filters: int = 64
    """Filters of the second convolution (3x3, stride 2)."""
    hidden: tuple[int, ...] = (256, 256, 256)
    """Widths of the dense ReLU layers after the concatenation."""
    image_scale: float = 1.0 / 255.0
    """Factor applied to the uint8 image before the first convolution."""


def _conv_out(size: int, kernel: int, stride: int) -> int:
    """Output length of a 'valid' convolution."""
    return (size - kernel) // stride + 1


class JNN(nn.Module):
    """Joint image + scalars Q-network; ``forward(image, scalars) -> Q`` of shape (B, n_actions).

    ``image`` is (B, H, W) or (B, C, H, W), any dtype (uint8 is scaled by ``image_scale``);
    ``scalars`` is (B, k) float32.
    """

    LAYERS: tuple[str, ...] = ("conv1", "conv2", "dense1", "dense2", "dense3", "head")

    def __init__(
        self,
        image_shape: tuple[int, ...],
        n_scalars: int,
        n_actions: int,
        config: NetworkConfig | None = None,
    ) -> None:
        super().__init__()
        cfg = config or NetworkConfig()
        self.config = cfg
        if len(image_shape) == 2:
            channels, height, width = 1, image_shape[0], image_shape[1]
        elif len(image_shape) == 3:
            channels, height, width = image_shape
        else:
            raise ValueError(f"image shape must be (H, W) or (C, H, W), got {image_shape}")
        self.image_shape = tuple(int(s) for s in image_shape)
        self.n_scalars = int(n_scalars)
        self.n_actions = int(n_actions)
        h1, w1 = _conv_out(height, 4, 4), _conv_out(width, 4, 4)
        if cfg.conv_layout == "channels_first":
            c2_in, h2_in, w2_in = cfg.conv1_filters, h1, w1
        elif cfg.conv_layout == "thesis_keras":
            # conv1's (C, H, W) output read as (H, W, C): height C, width H, W channels.
            c2_in, h2_in, w2_in = w1, cfg.conv1_filters, h1
        else:
            raise ValueError(f"unknown conv_layout {cfg.conv_layout!r}")
        h2, w2 = _conv_out(h2_in, 3, 2), _conv_out(w2_in, 3, 2)
        if min(h1, w1, h2, w2) < 1:
            raise ValueError(f"image {image_shape} too small for the JNN convolutions")
        self.conv1 = nn.Conv2d(channels, cfg.conv1_filters, kernel_size=4, stride=4)
        self.conv2 = nn.Conv2d(c2_in, cfg.conv2_filters, kernel_size=3, stride=2)
        self.n_features = cfg.conv2_filters * h2 * w2
        if len(cfg.hidden) != 3:
            raise ValueError("the JNN has exactly three dense layers (dense1..dense3)")
        widths = (self.n_features + self.n_scalars, *cfg.hidden)
        self.dense1 = nn.Linear(widths[0], widths[1])
        self.dense2 = nn.Linear(widths[1], widths[2])
        self.dense3 = nn.Linear(widths[2], widths[3])
        self.head = nn.Linear(widths[3], self.n_actions + (1 if cfg.dueling else 0))

    def forward(self, image: torch.Tensor, scalars: torch.Tensor) -> torch.Tensor:
        """Q-values (B, n_actions) for a batch of observations."""
        return self.q_from_features(self.features(image), scalars)

    def features(self, image: torch.Tensor) -> torch.Tensor:
        """The flattened conv2 features (B, n_features) of a batch of images."""
        x = image.float()
        if x.dim() == 3:
            x = x.unsqueeze(1)
        x = torch.relu(self.conv1(x * self.config.image_scale))
        if self.config.conv_layout == "thesis_keras":
            x = x.permute(0, 3, 1, 2)
        x = torch.relu(self.conv2(x))
        return x.flatten(1)

    def features_patches(self, image: torch.Tensor) -> torch.Tensor:
        """``features`` computed for bf16 (autocast, or a network whose weights are bf16): the
        same function, conv1 (kernel = stride = 4, 'valid') as one GEMM over the image's
        non-overlapping 4x4 patches (cut from the uint8 image, the scale folded into the
        weight), its output channels-last into conv2.

        On the dev CPU this took a third of the time of oneDNN's 1-channel convolution and the
        layout conversions around it (forward and backward).
        """
        dtype = self.conv1.weight.dtype  # bf16 on the bf16 learner's shadow network
        if torch.is_autocast_enabled("cpu"):
            dtype = torch.get_autocast_dtype("cpu")
        return self.features_from_patches(*self.conv1_patches(image, dtype))

    def features_from_patches(self, patches: torch.Tensor, dims: tuple[int, int, int]
                              ) -> torch.Tensor:
        """``features_patches`` from the image's ``conv1_patches`` (patches, (B, h1, w1))."""
        y = torch.relu_(F.linear(patches, self.conv1_matrix(), self.conv1.bias))
        return self.conv2_features(y, *dims, lambda x: torch.relu_(self.conv2(x).contiguous()))

    def conv1_patches(self, image: torch.Tensor, dtype: torch.dtype
                      ) -> tuple[torch.Tensor, tuple[int, int, int]]:
        """conv1's input as GEMM rows: the image's 4x4 patches (B * h1 * w1, C * 16) in
        ``dtype``, row order (B, h1, w1), column order the weight's (C, kh, kw); and (B, h1,
        w1)."""
        x = image if image.dim() == 4 else image.unsqueeze(1)
        b, c, h, w = x.shape
        h1, w1 = (h - 4) // 4 + 1, (w - 4) // 4 + 1
        x = x[:, :, : 4 * h1, : 4 * w1]
        if x.dtype == torch.uint8 and w == 4 * w1 and x.stride(-1) == 1 and all(
            st % 4 == 0 for st in (*x.stride()[:-1], x.storage_offset())
        ):
            # A patch row is 4 bytes: move them as int32 (6x faster than a byte-wise permute).
            rows = x.view(torch.int32).reshape(b, c, h1, 4, w1)
            patches = (
                rows.permute(0, 2, 4, 1, 3).contiguous().view(torch.uint8)
                .reshape(b * h1 * w1, c * 16).to(dtype)
            )
        else:
            patches = (
                x.to(dtype)
                .reshape(b, c, h1, 4, w1, 4)
                .permute(0, 2, 4, 1, 3, 5)  # (B, h1, w1, C, 4, 4): the weight's (C, kh, kw)
                .reshape(b * h1 * w1, c * 16)
            )
        return patches, (b, h1, w1)

    def conv1_matrix(self) -> torch.Tensor:
        """conv1's weight as the (filters, C * 16) matrix of ``conv1_patches``, the image
        scale folded in."""
        return self.conv1.weight.reshape(self.conv1.out_channels, -1) * self.config.image_scale

    def conv2_features(self, conv1_rows: torch.Tensor, b: int, h1: int, w1: int,
                       conv2: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """The flattened features from conv1's activated GEMM rows (B * h1 * w1, filters):
        ``conv2_input`` through ``conv2`` (conv2 and its ReLU, returning a contiguous NCHW
        tensor), flattened in (C, H, W) order."""
        return conv2(self.conv2_input(conv1_rows, b, h1, w1)).flatten(1)

    def conv2_input(self, conv1_rows: torch.Tensor, b: int, h1: int, w1: int) -> torch.Tensor:
        """conv2's input from conv1's activated GEMM rows (B * h1 * w1, filters): an NCHW view
        of the NHWC rows (the thesis_keras permute where configured), no copy."""
        y = conv1_rows.reshape(b, h1, w1, -1).permute(0, 3, 1, 2)  # NCHW view of NHWC
        if self.config.conv_layout == "thesis_keras":
            y = y.permute(0, 3, 1, 2)
        return y

    def q_from_features(self, features: torch.Tensor, scalars: torch.Tensor) -> torch.Tensor:
        """Q-values (B, n_actions) from ``features`` rows and their scalars: the dense layers
        and the head. Under autocast the concatenation takes the features' dtype."""
        return self.q_from_dense1(self.dense1(self.dense_input(features, scalars)))

    @staticmethod
    def dense_input(features: torch.Tensor, scalars: torch.Tensor) -> torch.Tensor:
        """dense1's input rows: the features and the scalars side by side (features' dtype)."""
        return torch.cat((features, scalars.to(features.dtype)), dim=1)

    def q_from_dense1(self, dense1_out: torch.Tensor) -> torch.Tensor:
        """Q-values from dense1's output (before its ReLU): dense2, dense3 and the head."""
        x = torch.relu(dense1_out)
        x = torch.relu(self.dense2(x))
        x = torch.relu(self.dense3(x))
        out = self.head(x)
        if not self.config.dueling:
            return out
        return dueling_combine(out[:, :1], out[:, 1:], self.config.dueling_type)

    def layer(self, name: str) -> nn.Module:
        """The sub-module called ``name`` (one of ``LAYERS``)."""
        if name not in self.LAYERS:
            raise ValueError(f"unknown layer {name!r}; the JNN has {', '.join(self.LAYERS)}")
        module: nn.Module = getattr(self, name)
        return module


def dueling_combine(
    value: torch.Tensor, advantage: torch.Tensor, kind: DuelingType
) -> torch.Tensor:
    """Q from V (B, 1) and A (B, n): 'avg' V + A - mean A, 'max' V + A - max A, 'naive' V + A."""
    if kind == "avg":
        return value + advantage - advantage.mean(dim=1, keepdim=True)
    if kind == "max":
        return value + advantage - advantage.max(dim=1, keepdim=True).values
    if kind == "naive":
        return value + advantage
    raise ValueError(f"unknown dueling type {kind!r}")


def image_shape_chw(shape: tuple[int, ...] | list[int]) -> tuple[int, int, int]:
    """An image shape with its channel axis: (H, W) -> (1, H, W), (C, H, W) as is. The
    environments' images are (1, H, W); checkpoints and replay memories written before they
    had the channel axis store (H, W), the same network and the same pixels."""
    if len(shape) == 2:
        return (1, int(shape[0]), int(shape[1]))
    if len(shape) == 3:
        return (int(shape[0]), int(shape[1]), int(shape[2]))
    raise ValueError(f"image shape must be (H, W) or (C, H, W), got {tuple(shape)}")


def observation_shapes(observation_space: gym.Space) -> tuple[tuple[int, ...], int]:
    """(image shape, number of scalars) of a ``Dict(image=Box, scalars=Box)`` space."""
    if not isinstance(observation_space, gym.spaces.Dict):
        raise ValueError("observation space must be Dict(image=Box, scalars=Box)")
    image = observation_space.spaces.get("image")
    scalars = observation_space.spaces.get("scalars")
    if not isinstance(image, gym.spaces.Box) or not isinstance(scalars, gym.spaces.Box):
        raise ValueError("observation space must be Dict(image=Box, scalars=Box)")
    if len(scalars.shape) != 1:
        raise ValueError(f"scalars must be a vector, got shape {scalars.shape}")
    return tuple(int(s) for s in image.shape), int(scalars.shape[0])


def build_jnn(
    observation_space: gym.Space, action_space: gym.Space, config: NetworkConfig | None = None
) -> JNN:
    """A JNN whose input and output sizes come from the env's spaces."""
    if not isinstance(action_space, gym.spaces.Discrete):
        raise ValueError("the JNN needs a Discrete action space")
    image_shape, n_scalars = observation_shapes(observation_space)
    return JNN(image_shape, n_scalars, int(action_space.n), config)


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (all, or only those with requires_grad)."""
    params = (p for p in module.parameters() if p.requires_grad or not trainable_only)
    return int(sum(int(np.prod(p.shape)) for p in params))
