"""KPConv-FPN: the encoder that turns a cloud into superpoints with features, and the decoder back to fine points.

Encoder (as GeoTransformer's KPConv-FPN): stage 0 is a KPConv block (input_dim -> init_dim) and a residual block
(-> 2 init_dim); every later stage s opens with a strided residual block from stage s - 1 (radius and sigma of
stage s - 1, max-pool shortcut) followed by two residual blocks at stage s. Widths double per stage,
``init_dim * 2^(s+1)``, except the last (superpoint) stage, whose width is ``coarse_dim``: the compact presets cap it
there instead of carrying 512-1024 channels into the transformer's input projection.

Decoder (the FPN head of KPConv and GeoTransformer): from the superpoints up to ``fine_stage``, each step upsamples
to the next finer stage by nearest neighbour (column 0 of the upsampling list), concatenates the encoder features of
that stage (skip connection) and applies a unary block; the last step is a plain linear layer with
``fine_dim + 1`` outputs: the per-point features and one logit turned into the overlap score by a sigmoid. The
paper's "decoder based on KPConv layers" is this FPN head (KPConv's own segmentation decoder is unary too). Its
input at the superpoints is the caller's transformer output concatenated with the superpoint overlap scores
(``decoder_input_dim = hidden + 1``). Output features are not normalised; the matching heads do that.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import nn

from flat_ros.geometry.pyramid import Pyramid
from flat_ros.model.kpconv import ConvBlock, KernelGeometry, ResidualBlock, UnaryBlock, gather, kernel_points


def nearest_upsample(feats: torch.Tensor, upsampling: torch.Tensor) -> torch.Tensor:
    """Features of each finer point copied from its nearest coarser point (a zero row where it has none)."""
    padded = torch.cat([feats, feats.new_zeros((1, feats.shape[1]))], dim=0)
    return gather(padded, upsampling[:, 0])


class KPConvFPN(nn.Module):
    """Encoder/decoder over a neighbour pyramid, built from a preset's ``backbone`` and ``preprocessing`` sections."""

    def __init__(self, backbone_cfg: dict[str, Any], preprocessing_cfg: dict[str, Any],
                 decoder_input_dim: int) -> None:
        super().__init__()
        self.num_stages = int(preprocessing_cfg["num_stages"])
        self.fine_stage = int(backbone_cfg["fine_stage"])
        self.fine_dim = int(backbone_cfg["fine_dim"])
        self.input_dim = int(backbone_cfg["input_dim"])
        self.decoder_input_dim = int(decoder_input_dim)
        if self.num_stages < 2:
            raise ValueError(f"KPConv-FPN needs at least 2 pyramid stages, got num_stages={self.num_stages}")
        if not 0 <= self.fine_stage <= self.num_stages - 2:
            raise ValueError(f"fine_stage must lie in [0, {self.num_stages - 2}] for {self.num_stages} stages, "
                             f"got {self.fine_stage}")
        voxel = float(preprocessing_cfg["voxel_size"])
        kernel_size = int(backbone_cfg["kernel_size"])
        self.radii = [float(preprocessing_cfg["radius_factor"]) * voxel * 2 ** s for s in range(self.num_stages)]
        self.sigmas = [float(backbone_cfg["sigma_factor"]) * voxel * 2 ** s for s in range(self.num_stages)]
        self.register_buffer("unit_kernel", kernel_points(kernel_size, 1.0), persistent=False)
        init_dim, groups = int(backbone_cfg["init_dim"]), int(backbone_cfg["group_norm"])
        self.widths = [init_dim * 2 ** (s + 1) for s in range(self.num_stages - 1)] + [int(backbone_cfg["coarse_dim"])]

        stages = [nn.ModuleList([ConvBlock(self.input_dim, init_dim, kernel_size, groups),
                                 ResidualBlock(init_dim, self.widths[0], kernel_size, groups)])]
        for s in range(1, self.num_stages):
            before, width = self.widths[s - 1], self.widths[s]
            stages.append(nn.ModuleList([ResidualBlock(before, before, kernel_size, groups, strided=True),
                                         ResidualBlock(before, width, kernel_size, groups),
                                         ResidualBlock(width, width, kernel_size, groups)]))
        self.encoder = nn.ModuleList(stages)

        self.decoder_stages = list(range(self.num_stages - 2, self.fine_stage - 1, -1))   # coarse to fine
        decoder: list[nn.Module] = []
        incoming = self.decoder_input_dim
        for s in self.decoder_stages:
            channels = incoming + self.widths[s]
            decoder.append(nn.Linear(channels, self.fine_dim + 1) if s == self.fine_stage
                           else UnaryBlock(channels, self.widths[s], groups))
            incoming = self.widths[s]
        self.decoder = nn.ModuleList(decoder)

    def _geometry(self, pyramid: Pyramid, query: int, support: int, neighbors: torch.Tensor) -> KernelGeometry:
        """Kernel geometry of a neighbour list from stage ``support`` to stage ``query`` (radius of ``support``)."""
        return KernelGeometry.build(pyramid.points[query], pyramid.points[support], neighbors,
                                    self.unit_kernel * self.radii[support], self.sigmas[support])

    def _check_pyramid(self, pyramid: Pyramid) -> None:
        if pyramid.num_stages != self.num_stages:
            raise ValueError(f"the backbone expects a {self.num_stages}-stage pyramid, got {pyramid.num_stages}")

    def encode(self, feats: torch.Tensor, pyramid: Pyramid) -> list[torch.Tensor]:
        """Per-stage encoder features [(N_0, w_0), ..., (N_{S-1}, coarse_dim)]; the last are the superpoints'."""
        self._check_pyramid(pyramid)
        if feats.shape != (pyramid.points[0].shape[0], self.input_dim):
            raise ValueError(f"encoder input must be ({pyramid.points[0].shape[0]}, {self.input_dim}), "
                             f"got {tuple(feats.shape)}")
        outputs = []
        for s, blocks in enumerate(self.encoder):
            same_stage = self._geometry(pyramid, s, s, pyramid.neighbors[s])
            for block in blocks:
                if isinstance(block, ResidualBlock) and block.strided:
                    feats = block(feats, self._geometry(pyramid, s, s - 1, pyramid.subsampling[s - 1]))
                else:
                    feats = block(feats, same_stage)
            outputs.append(feats)
        return outputs

    def decode(self, coarse: torch.Tensor, encoder_feats: list[torch.Tensor],
               pyramid: Pyramid) -> tuple[torch.Tensor, torch.Tensor]:
        """Fine features (N_fine, fine_dim) and overlap scores (N_fine,) in [0, 1] at stage ``fine_stage``, from
        (N_{S-1}, decoder_input_dim) superpoint features and the encoder's per-stage features."""
        self._check_pyramid(pyramid)
        if len(encoder_feats) != self.num_stages:
            raise ValueError(f"decode needs {self.num_stages} encoder feature maps, got {len(encoder_feats)}")
        if coarse.shape != (pyramid.points[-1].shape[0], self.decoder_input_dim):
            raise ValueError(f"decoder input must be ({pyramid.points[-1].shape[0]}, {self.decoder_input_dim}), "
                             f"got {tuple(coarse.shape)}")
        latent = coarse
        for block, s in zip(self.decoder, self.decoder_stages):
            latent = block(torch.cat([nearest_upsample(latent, pyramid.upsampling[s]), encoder_feats[s]], dim=1))
        return latent[:, :self.fine_dim], torch.sigmoid(latent[:, self.fine_dim])
