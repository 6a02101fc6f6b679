"""AF-SfMLearner's flow networks: PositionNet (optical flow) and TransformNet (appearance flow).

Both are a 2-image `ResnetEncoder` (no input normalisation, as AF-SfMLearner) and the Monodepth2
U-Net trunk (`MultiScaleDecoder`) with their own heads.

**Flow channel order and unit.** `PositionNet` outputs channel 0 = horizontal displacement `u`
(columns, positive to the right) and channel 1 = vertical displacement `v` (rows, positive down),
the order of `selfsup_depth.warp.flow_warp`. AF-SfMLearner's code uses `(dy, dx)`; the network is
learned, so only the labels differ, but weights trained by AF-SfMLearner's code need their two
channels swapped. The flow is in pixels of the resolution it is used at. AF-SfMLearner upsamples
every `flow_s` bilinearly to the full resolution *without* rescaling its values and warps there,
so all scales are read as full-resolution pixels; a recipe that does the same must not multiply
by `2**s`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from selfsup_depth.networks.depth_decoder import DEFAULT_DECODER_CHANNELS, MultiScaleDecoder
from selfsup_depth.networks.resnet import Normalization, ResnetEncoder

__all__ = ["PositionNet", "TransformNet"]


class PositionNet(nn.Module):
    """Optical flow from the target grid into the source: `flow_warp(source, flow_0)` registers it.

    2-channel 3x3 heads (zero padding) initialised from N(0, `head_init_std`) with zero bias and no
    activation, so that the initial flow is almost zero.

    Args:
        num_layers: ResNet depth of the encoder (18).
        normalize: the encoder's input normalisation (None in AF-SfMLearner).
        scales: output scales.
        head_init_std: standard deviation of the heads' initial weights (1e-5).
        decoder_channels: channels of the five decoder levels.

    Shape:
        - Input: `source`, `target` `(B, 3, H, W)` in [0, 1] (stacked `[source, target]`), `H`, `W`
          multiples of 32.
        - Output: `{"flow_s": (B, 2, H / 2^s, W / 2^s)}`, channels `(u, v)` in pixels (module docs).

    Examples:
        >>> net = PositionNet()
        >>> source, target = torch.rand(2, 1, 3, 64, 64)
        >>> flow = net(source, target)["flow_0"]
        >>> tuple(flow.shape), bool(flow.abs().max() < 0.1)
        ((1, 2, 64, 64), True)
    """

    num_input_images = 2

    def __init__(
        self,
        num_layers: int = 18,
        normalize: Normalization = None,
        scales: Sequence[int] = (0, 1, 2, 3),
        head_init_std: float = 1e-5,
        decoder_channels: Sequence[int] = DEFAULT_DECODER_CHANNELS,
    ) -> None:
        super().__init__()
        self.encoder = ResnetEncoder(num_layers, 2, normalize)
        self.decoder = MultiScaleDecoder(
            self.encoder.out_channels,
            num_output_channels=2,
            scales=scales,
            decoder_channels=decoder_channels,
            activation=None,
            prefix="flow",
            head_padding="zeros",
            head_init_std=head_init_std,
        )

    def forward(self, source: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
        """Flow on the target grid pointing into `source`; swap the arguments for the reverse flow."""
        return self.decoder(self.encoder(source, target))


class TransformNet(nn.Module):
    """Appearance flow: a per-pixel additive brightness change in [-1, 1] (tanh 3-channel heads).

    AF-SfMLearner feeds it the source registered onto the target grid and the target; the calibrated
    target is `clamp(target + transform_s * mask, 0, 1)`.

    Args:
        num_layers: ResNet depth of the encoder (18).
        normalize: the encoder's input normalisation (None in AF-SfMLearner).
        scales: output scales.
        decoder_channels: channels of the five decoder levels.

    Shape:
        - Input: `registered`, `target` `(B, 3, H, W)` in [0, 1], `H`, `W` multiples of 32.
        - Output: `{"transform_s": (B, 3, H / 2^s, W / 2^s)}` in [-1, 1].

    Examples:
        >>> net = TransformNet()
        >>> registered, target = torch.rand(2, 1, 3, 64, 64)
        >>> tuple(net(registered, target)["transform_1"].shape)
        (1, 3, 32, 32)
    """

    num_input_images = 2

    def __init__(
        self,
        num_layers: int = 18,
        normalize: Normalization = None,
        scales: Sequence[int] = (0, 1, 2, 3),
        decoder_channels: Sequence[int] = DEFAULT_DECODER_CHANNELS,
    ) -> None:
        super().__init__()
        self.encoder = ResnetEncoder(num_layers, 2, normalize)
        self.decoder = MultiScaleDecoder(
            self.encoder.out_channels,
            num_output_channels=3,
            scales=scales,
            decoder_channels=decoder_channels,
            activation="tanh",
            prefix="transform",
        )

    def forward(self, registered: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
        """Predict the brightness change that calibrates `target` towards `registered`."""
        return self.decoder(self.encoder(registered, target))
