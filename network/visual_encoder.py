"""Visual feature encoder, Eq. 1: F_V = FlowNet([P_ref; P_tar]).

The paper: "six convolutional layers, each followed by a ReLU", on the two consecutive frames concatenated
channel-wise, "the front-end convolution part of FlowNetS", then "a pooling layer" and "a fully connected layer"
to F_V. Choices where the paper is vague:
- The six layers are FlowNetS conv1, conv2, conv3, conv3_1, conv4, conv4_1 (kernels 7, 5, 5, 3, 3, 3, strides
  2, 2, 2, 1, 2, 1, widths 64, 128, 256, 256, 512, 512 at paper scale); padding (k - 1) / 2 as in FlowNetS. The
  widths, kernels and strides come from the config, so a CPU-scale encoder is the same code, narrower.
- ReLU (the paper says ReLU, FlowNetS itself uses leaky ReLU), no batch norm (neither mentions one).
- Pooling: adaptive average pooling to a fixed (h, w) grid (`pool_size`), so the FC layer's size does not depend on
  the image size, and the grid keeps coarse spatial layout, which carries the direction of motion.
- He (Kaiming) normal initialisation of the convs, zero biases (FlowNet implementations initialise their convs
  explicitly too): PyTorch's default conv init shrinks the input-dependent signal about 3x per conv + ReLU, which
  leaves F_V nearly the same for every input at initialisation, six layers down.
- Input normalisation happens here: images come in as floats in [0, 1] and each image of the pair is
  standardised to zero mean and unit variance over its pixels (for colour, over its three channels together), so
  that conv1 gets unit-variance input in every lighting (dark, low-contrast images would otherwise barely reach
  it: docs/experiments.md) and exposure flicker between the two frames, which is not motion, is removed. Colour
  images share one mean and std over their channels: exposure is one gain for all channels, and standardising
  each channel on its own would erase the colour (every image would look grey-balanced) and blow up the noise of
  a channel with little contrast.
"""
from __future__ import annotations

import torch
from torch import nn

from network.config import VisualEncoderConfig


class VisualEncoder(nn.Module):
    """Image pairs -> F_V.

    Shape: forward(pairs (N, 2C, H, W) float in [0, 1], reference frame channels first) -> (N, feature_dim).
    """

    def __init__(self, cfg: VisualEncoderConfig):
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        in_ch = 2 * cfg.image_channels
        for out_ch, k, s in zip(cfg.conv_channels, cfg.kernel_sizes, cfg.strides):
            layers += [nn.Conv2d(in_ch, out_ch, k, stride=s, padding=(k - 1) // 2), nn.ReLU(inplace=True)]
            in_ch = out_ch
        self.convs = nn.Sequential(*layers)
        for layer in layers:
            if isinstance(layer, nn.Conv2d):
                nn.init.kaiming_normal_(layer.weight, nonlinearity="relu")
                nn.init.zeros_(layer.bias)
        self.pool = nn.AdaptiveAvgPool2d(cfg.pool_size)
        self.fc = nn.Linear(in_ch * cfg.pool_size[0] * cfg.pool_size[1], cfg.feature_dim)

    def forward(self, pairs: torch.Tensor) -> torch.Tensor:
        x = self.convs(standardize_pairs(pairs, self.cfg.image_channels))
        return self.fc(torch.flatten(self.pool(x), 1))


def standardize_pairs(pairs: torch.Tensor, channels: int) -> torch.Tensor:
    """pairs (N, 2C, H, W) -> the same with each of the two images (its C channels together) at zero mean and
    unit variance over its pixels. With C = 1 this is exactly a per-channel standardisation."""
    N, C2, H, W = pairs.shape
    images = pairs.reshape(N, 2, channels, H, W)
    mean = images.mean(dim=(2, 3, 4), keepdim=True)
    std = images.std(dim=(2, 3, 4), keepdim=True)
    return ((images - mean) / (std + 1e-3)).reshape(N, C2, H, W)  # + 1e-3: a uniform (black) image stays finite


def stack_pairs(images: torch.Tensor) -> torch.Tensor:
    """images (B, S+1, C, H, W) -> pairs (B*S, 2C, H, W): [P_ref; P_tar] = [frame k; frame k+1] channel-wise."""
    B, n, C, H, W = images.shape
    pairs = torch.cat([images[:, :-1], images[:, 1:]], dim=2)
    return pairs.reshape(B * (n - 1), 2 * C, H, W)
